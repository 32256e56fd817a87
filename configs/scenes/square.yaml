# Counterpart of the real-world "square" scene [VIUNet]: one hand-held-like holonomic platform with
# one tag walking a rectangle in a small 5 x 2 x 1 m room with 4 corner anchors; real-radio noise
# (positive bias +0.25 m per pair, more noise and drift).
description: single robot, single tag, 4 anchors, rectangle loop, small 5 x 2 x 1 m room
env:
  num_robots: 1
  world: {width: 5.0, depth: 2.0, ceiling: 1.0}
  robot: {kind: ground, drive: holonomic, radius: 0.15, max_speed: 0.6, max_yaw_rate: 2.0,
          num_tags: 1, tag_z: 0.5}
  anchors:
    count: 4
    layout: explicit
    positions: [[-2.4, -0.9, 0.2], [2.4, -0.9, 0.9], [2.4, 0.9, 0.2], [-2.4, 0.9, 0.9]]
  uwb: {noise_std: 0.08, bias_mean: 0.25, bias_std: 0.1, drift_std: 0.04, drift_tau: 20.0,
        dropout: 0.05, outlier_prob: 0.005, outlier_max: 10.0, max_range: 20.0}
  camera: {enabled: false}
  odometry: {vel_std: 0.04, vel_frac: 0.05}
  task: {name: navigation, goal_margin: 1.0}
trajectory: {kind: rectangle, speed: 0.6, size: 0.85, margin: 0.3}
splits:
  finetune: {seed: 2001, frames: 150}
  test: {seed: 2002, frames: 300}
