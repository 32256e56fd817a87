# The formation curriculum 2 -> 4 -> 8 -> 16 robots with the formation as a grid behind the
# leader (task.shape grid: a 4 x 4 block 0.8 m apart fits the 10 m cluttered lab at 16 robots,
# where the wedge's 6.4 m half-width does not), the leader's turns bounded by the farthest
# slot's speed (feasible_turns) and each follower told its slot's velocity (slot_velocity, the
# leader's broadcast command). The policy starts as a behaviour clone of the scripted
# controller (bc_episodes per robot count, agents/bc.py), then PPO runs the curriculum with the
# scripted controller kept as a teacher (guide_epochs: after every PPO update, that many passes
# fitting the policy's mean action to the scripted actions on the rollout's own observations,
# agents.bc.GuideCallback); the best of the held-out validations at 16 robots is kept. Ground
# truth in the loop. `--set guide_epochs=0` gives session 17's unguided run (pass `--save` to keep
# the shipped file: save_path below is the package's checkpoint).
name: curriculum_grid
scenario: cluttered_lab
env: {max_steps: 200, task: {shape: grid, feasible_turns: true, slot_velocity: true}}
robots: [2, 4, 8, 16]
slots: 16
tracker: oracle
seed: 0
bc_episodes: 5
bc_epochs: 30
guide_epochs: 10
guide_learning_rate: 0.0003
log_std_init: -1.5
total_timesteps: 524288
n_steps: 128
batch_size: 512
n_epochs: 5
learning_rate: 0.0001
gamma: 0.98
curriculum_threshold: 0.8
curriculum_window: 20
checkpoint_every: 131072
validate_every: 65536     # 20 held-out 400-step episodes at 16 robots (seeds 5000..)
validate_episodes: 20
out_dir: out/train
save_path: agents/checkpoints/curriculum_grid.zip   # shipped (README: 16 robots on the grid)
