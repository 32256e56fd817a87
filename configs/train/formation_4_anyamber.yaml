# Formation, 4 robots, cluttered lab, the AnyAmber tracker (shipped checkpoint) in the loop:
# every robot acts on its own AnyAmber view. Starts from the oracle policy (init_policy) and
# keeps training with AnyAmber estimates.
name: formation_4_anyamber
scenario: cluttered_lab
env: {max_steps: 200}
robots: [4]
slots: 16
tracker: anyamber
tracker_kwargs: {range_mode: filtered, loop_options: false}  # as trained in session 2 (the default is raw since session 4; the wrapper's loop options since session 25)
covariance_features: false
seed: 0
init_policy: agents/checkpoints/formation_oracle.zip
total_timesteps: 65536
n_steps: 128
batch_size: 512
n_epochs: 10
learning_rate: 0.0003
gamma: 0.98
checkpoint_every: 16384
out_dir: out/train
save_path: agents/checkpoints/formation_anyamber.zip
