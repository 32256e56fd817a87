# Formation, 4 robots, noisy-oracle (0.5 m / 0.1 rad per view, robot and step) in the loop,
# from the oracle policy: how much of the loss under a tracker with learnable errors does
# training in the loop recover (question 2 with a tracker that is not divergent).
name: formation_4_noisy05
scenario: cluttered_lab
env: {max_steps: 200}
robots: [4]
slots: 16
tracker: noisy-oracle
tracker_kwargs: {sigma_m: 0.5, sigma_yaw: 0.1}
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 262144
n_steps: 128
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.98
checkpoint_every: 65536
out_dir: out/train
save_path: agents/checkpoints/formation_noisy05.zip
