# For tests: 2 robots, short episodes, a few thousand steps.
name: tiny
scenario: cluttered_lab
env: {max_steps: 40, world: {random_obstacles: 0}}
robots: [2]
slots: 4
tracker: oracle
total_timesteps: 4096
n_steps: 64
batch_size: 128
n_epochs: 4
checkpoint_every: 100000
out_dir: out/train
