# Simulated counterpart of the paper's sim-spiral test scene: 6 aerial robots with 2 tags each and
# cameras, no anchors, flying a shared breathing spiral up and down in a 20 x 20 x 2 m volume.
description: 6 aerial robots, 2 tags, bearings, no anchors, spirals with varying z, 20 x 20 x 2 m
env:
  num_robots: 6
  world: {width: 20.0, depth: 20.0, ceiling: 2.0}
  robot: {kind: aerial, drive: holonomic, radius: 0.2, max_speed: 1.0, max_yaw_rate: 2.0,
          max_vz: 0.5, z_min: 0.3, z_max: 1.9, num_tags: 2, tag_radius: 0.15, tag_z: 0.0,
          tag_dz: 0.05}
  anchors: {count: 0}
  uwb: {noise_std: 0.05, bias_mean: 0.1, bias_std: 0.05, drift_std: 0.02, dropout: 0.02}
  camera: {enabled: true, fov_h_deg: 120.0, fov_v_deg: 90.0, max_range: 12.0, noise_deg: 0.3,
           miss_prob: 0.05, clutter_rate: 0.3, max_detections: 8}
  task: {name: formation, shape: circle, spacing: 1.5}
trajectory: {kind: spiral, size: 0.8, spiral_inner: 0.4, spiral_period: 30.0, z_period: 20.0}
splits:
  finetune: {seed: 7001, frames: 150}
  test: {seed: 7002, frames: 300}
