# Counterpart of the real-world "plane" scene: 3 ground robots with 6 tags each on a nearly flat
# ring (2 cm height difference), no camera and no anchors: the z axis is only weakly constrained.
description: 3 robots, 6 nearly coplanar tags, no bearings, no anchors, 10 x 10 x 2 m
env:
  num_robots: 3
  world: {width: 10.0, depth: 10.0, ceiling: 2.0}
  robot: {kind: ground, drive: unicycle, radius: 0.25, max_speed: 0.8, max_yaw_rate: 2.0,
          num_tags: 6, tag_radius: 0.25, tag_z: 0.15, tag_dz: 0.02}
  anchors: {count: 0}
  uwb: {noise_std: 0.06, bias_mean: 0.2, bias_std: 0.08, drift_std: 0.02, dropout: 0.03}
  camera: {enabled: false}
  task: {name: formation, shape: line, spacing: 1.5}
trajectory: {kind: circle, layout: tiled, speed: 0.5, size: 0.8, margin: 0.5}
splits:
  finetune: {seed: 8001, frames: 150}
  test: {seed: 8002, frames: 400}
