# The curriculum's 16-robot stage in the 20 x 20 m hall without its boxes, from
# agents/checkpoints/curriculum_16.zip. The robots sense no obstacles (no observation of boxes),
# so in the boxed hall the outer followers of a 13 m wide wedge keep running into boxes they
# cannot see; this run separates scaling to 16 robots from that. Ground truth in the loop.
name: curriculum_open_hall
scenario: cluttered_hall
env: {max_steps: 200, world: {random_obstacles: 0}}
robots: [16]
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
critic_warmup: 65536
curriculum_threshold: 0.8
curriculum_window: 20
checkpoint_every: 65536
out_dir: out/train
save_path: out/train/curriculum_open_hall.zip
