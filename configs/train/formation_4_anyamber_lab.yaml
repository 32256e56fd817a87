# Formation, 4 robots, the anchored lab (cluttered_lab plus four wall anchors), the shipped
# AnyAmber tracker in the loop with GRU-vetted raw ranges (range_mode raw: no filter lag, which
# the controller feels; measured with the oracle policy, session 5: success 0.75 raw vs 0.55
# filtered) and the wrapper's calibrated range bias.
# Starts from the oracle policy and keeps training on every robot's own AnyAmber estimate, with
# a small learning rate (3e-4 x 10 epochs degraded the policy in the loop: success 0.75 -> 0.46)
# and, first, 16,384 timesteps that train only the value function (critic_warmup): the loaded
# critic was fitted to another tracker's returns, and updating the policy on its advantages
# undid what the oracle policy knew (session 6, 40 episodes on AnyAmber: 0.575 without the
# warm-up, 0.725 with it; same seed).
name: formation_4_anyamber_lab
scenario: anchored_lab
env: {max_steps: 200}
robots: [4]
slots: 16
tracker: anyamber
tracker_kwargs: {range_mode: raw, loop_options: false}  # as trained (the wrapper's loop options came in session 25)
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
save_path: agents/checkpoints/formation_anyamber_lab.zip
