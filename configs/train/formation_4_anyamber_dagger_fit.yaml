# As formation_4_anyamber_dagger.yaml, with the two in-loop AnyAmber options of README session 22
# in the student's and the teacher's loop (since session 25 the wrapper's default loop options
# for anyamber; set here explicitly): motion-heading fits whose track misfits the odometry by
# more than 0.25 are left unjudged, and a bearing re-vote needs three agreeing proposals.
# Evaluate it with --trackers anyamber (or the explicit
# anyamber:heading_fit_misfit=0.25:revote_frames=3).
name: formation_4_anyamber_dagger_fit
scenario: cluttered_lab
robots: [4]
slots: 16
tracker: anyamber
tracker_kwargs: {heading_fit_misfit: 0.25, revote_frames: 3}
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
save_path: out/train/formation_anyamber_dagger_fit.zip  # not shipped (README session 23)
