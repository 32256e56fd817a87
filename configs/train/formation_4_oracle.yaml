# Formation, 4 robots, cluttered lab, ground truth in the loop (the upper bound policy).
name: formation_4_oracle
scenario: cluttered_lab
env: {max_steps: 200}
robots: [4]
slots: 16
tracker: oracle
seed: 0
total_timesteps: 1500000
n_steps: 128
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.98
checkpoint_every: 200000
out_dir: out/train
save_path: agents/checkpoints/formation_oracle.zip
