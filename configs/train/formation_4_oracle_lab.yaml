# The control for formation_4_anyamber_lab.yaml: the same start (the oracle policy), budget,
# learning rate and critic warm-up in the anchored lab, with ground truth in the loop, so the
# policy trained with AnyAmber is compared with one trained the same way without it (session 6).
name: formation_4_oracle_lab
scenario: anchored_lab
env: {max_steps: 200}
robots: [4]
slots: 16
tracker: oracle
covariance_features: false
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 65536
n_steps: 128
batch_size: 512
n_epochs: 5
learning_rate: 0.0001
critic_warmup: 16384
gamma: 0.98
checkpoint_every: 16384
out_dir: out/train
save_path: out/train/formation_oracle_lab.zip
