# PPO alone on the grid formation: the curriculum's 8 -> 16 stage with task.shape grid (a 4 x 4
# block 0.8 m apart fits the 10 m cluttered lab at 16 robots) and bounded turns, from
# agents/checkpoints/curriculum_16.zip (the wedge curriculum). Ground truth in the loop. Session
# 17's first grid runs (README, "Localization in the loop"): seeds 0, 0, 1 ended at 0.75, 0.00,
# 0.15 success at 16 robots; with `--set validate_every=65536 --set validate_episodes=10`
# (best validation kept) 0.375 / 0.625. configs/train/curriculum_grid.yaml starts from a clone
# of the scripted controller instead. Not shipped.
name: curriculum_grid_ppo
scenario: cluttered_lab
env: {max_steps: 200, task: {shape: grid, feasible_turns: true}}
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
checkpoint_every: 131072
out_dir: out/train
save_path: out/train/curriculum_grid_ppo.zip
