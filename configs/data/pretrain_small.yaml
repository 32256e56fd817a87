# Smaller pretraining corpus for the shipped checkpoint on the 2-core CPU:
# 80 random scenes x 2 trajectories x 250 frames = 160 trajectories, 40000 frames.
# The generator never produces a test scene (configs/scenes/*).
# Generate: amber data generate --config configs/data/pretrain_small.yaml --out out/corpus/pretrain_small
name: pretrain_small
seed: 20240601
scenes: 80
trajectories_per_scene: 2
frames: 250
float32: true
generator:
  robots: [1, 16]
  tags: [1, 6]
  anchors: [0, 36]
  single_robot_min_anchors: 3
  p_no_anchors: 0.35
  p_aerial: 0.35
  p_holonomic: 0.5
  p_camera_off: 0.2
  p_odometry_off: 0.1
  p_weak_z: 0.15
  p_fast: 0.25
  layouts: [open, boxes, forest, corridor]
  kinds: [circle, spiral, figure8, rectangle, lawnmower, waypoints]
  dt: [0.1]
  max_arena: 150.0
