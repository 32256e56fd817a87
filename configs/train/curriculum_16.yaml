# Second part of the curriculum: 8 -> 16 robots, starting from agents/checkpoints/curriculum.zip
# (which reached the 8-robot stage of configs/train/curriculum.yaml). Ground truth in the loop.
name: curriculum_16
scenario: cluttered_lab
env: {max_steps: 200}
robots: [8, 16]
slots: 16
tracker: oracle
seed: 0
init_policy: agents/checkpoints/curriculum.zip
total_timesteps: 262144
n_steps: 128
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.98
curriculum_threshold: 0.8
curriculum_window: 20
checkpoint_every: 65536
out_dir: out/train
save_path: agents/checkpoints/curriculum_16.zip
