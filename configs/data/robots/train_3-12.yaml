# EGAT training corpus: 40 scenes x 2 trajectories x 200 frames (16,000 frames; every training set the same size, so about the same number of EGAT problems).
# Scene mix of configs/data/pretrain_small.yaml with generator.robots: [3, 12].
# Used by amber_loc/experiment_robots.py (paper Fig. 8 counterpart); generate alone with:
# amber data generate --config configs/data/robots/train_3-12.yaml --out out/fig8/corpora/train_3-12
name: robots_train_3-12
seed: 20251312
scenes: 40
trajectories_per_scene: 2
frames: 200
float32: true
generator:
  robots: [3, 12]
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
