# EGAT test corpus (seeds disjoint from the training corpora): 6 scenes x 1 trajectory x 120 frames.
# Scene mix of configs/data/pretrain_small.yaml with generator.robots: [3, 3].
# Used by amber_loc/experiment_robots.py (paper Fig. 8 counterpart); generate alone with:
# amber data generate --config configs/data/robots/test_3.yaml --out out/fig8/corpora/test_3
name: robots_test_3
seed: 20259003
scenes: 6
trajectories_per_scene: 1
frames: 120
float32: true
generator:
  robots: [3, 3]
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
