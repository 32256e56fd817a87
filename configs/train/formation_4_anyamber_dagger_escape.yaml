# Formation, 4 robots, the anchor-free cluttered lab, the AnyAmber tracker in the loop, trained
# by imitation on its own states (agents/dagger.py) as formation_4_anyamber_dagger.yaml, with
# two changes: the teacher is the scripted controller with its escape from obstacles
# (scripted:escape=1.5, amber_env/scripted.py), which frees followers pinned against boxes the
# observation does not show, and 40 fitting passes a round instead of 20 (its labels fit
# slower). The escape reads only odometry, so the teacher keeps its robustness to the tracker.
# Session 28; 40 passes and shipped in session 29; README "A teacher that escapes obstacles".
name: formation_4_anyamber_dagger_escape
scenario: cluttered_lab
robots: [4]
slots: 16
tracker: anyamber
tracker_kwargs: {loop_options: false}  # as the session-19 student, for a like-for-like comparison
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 0
dagger_teacher: "scripted:escape=1.5"
dagger_teacher_view: estimate
dagger_rounds: 4
dagger_episodes: 10
dagger_beta: 0.5
dagger_epochs: 40   # twice the session-19 student's passes: the escape's labels fit slower (README)
dagger_learning_rate: 0.0003
out_dir: out/train
save_path: agents/checkpoints/formation_anyamber_dagger_escape.zip   # shipped (session 29)
