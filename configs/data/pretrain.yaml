# Default pretraining corpus (paper scale: >= 100 scenes, >= 200 trajectories, >= 100k frames):
# 120 random scenes x 2 trajectories x 420 frames = 240 trajectories, 100800 frames.
# Generate: amber data generate --config configs/data/pretrain.yaml --out out/corpus/pretrain
name: pretrain
seed: 20240601
scenes: 120
trajectories_per_scene: 2
frames: 420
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
