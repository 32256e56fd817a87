# Formation, 4 robots, the anchor-free cluttered lab, the AnyAmber tracker (shipped checkpoint,
# default options) in the loop, trained by imitation on its own states (agents/dagger.py): the
# policy acts on its AnyAmber view and the scripted controller, answering the same estimates,
# labels every state the policy visits (DAgger). Starts from the oracle policy's weights;
# episodes of the scenario's own length (400 steps). The privileged variant, the oracle policy
# acting on the truth as the teacher: --set dagger_teacher=agents/checkpoints/formation_oracle.zip
# --set dagger_teacher_view=truth (README: it does much worse).
name: formation_4_anyamber_dagger
scenario: cluttered_lab
robots: [4]
slots: 16
tracker: anyamber
tracker_kwargs: {loop_options: false}  # as trained in session 19 (the wrapper's loop options came in session 25)
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 0
dagger_teacher: scripted
dagger_teacher_view: estimate
dagger_rounds: 4
dagger_episodes: 10
dagger_beta: 0.5
dagger_epochs: 20
dagger_learning_rate: 0.0003
out_dir: out/train
save_path: agents/checkpoints/formation_anyamber_dagger.zip
