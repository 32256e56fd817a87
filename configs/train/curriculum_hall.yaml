# The curriculum's 8 -> 16 stage in the 20 x 20 m cluttered hall, where a 16-robot wedge fits
# (it does not in the 10 m lab), from agents/checkpoints/curriculum_16.zip. Ground truth in the loop.
# Measured with the hall's turns unbounded (before task.feasible_turns): 0.40 at 8 and 0.00 at
# 16 robots after this run (the start scored 0.90 / 0.40); with feasible_turns 0.60 / 0.25
# (the start 0.85 / 0.35; 20 episodes, README).
name: curriculum_hall
scenario: cluttered_hall
env: {max_steps: 200}
robots: [8, 16]
slots: 16
tracker: oracle
seed: 0
init_policy: agents/checkpoints/curriculum_16.zip
total_timesteps: 1048576
n_steps: 128
batch_size: 512
n_epochs: 5
learning_rate: 0.0001
gamma: 0.98
curriculum_threshold: 0.8
curriculum_window: 20
checkpoint_every: 65536
out_dir: out/train
save_path: out/train/curriculum_hall.zip  # not shipped: worse than its start at 16 robots
