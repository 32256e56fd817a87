# Formation curriculum over robot counts 2 -> 4 -> 8 -> 16 (16 slots: 8x2, 4x4, 2x8, 1x16),
# advancing when 80 % of the last 20 episodes of a stage succeed. Ground truth in the loop.
# init_policy: starts from the 4-robot oracle policy (remove it to train from scratch, which
# needs far more steps than this machine had).
name: curriculum
scenario: cluttered_lab
env: {max_steps: 200}
robots: [2, 4, 8, 16]
slots: 16
tracker: oracle
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 327680
n_steps: 128
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.98
curriculum_threshold: 0.8
curriculum_window: 20
checkpoint_every: 65536
out_dir: out/train
save_path: agents/checkpoints/curriculum.zip
