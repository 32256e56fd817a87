# Counterpart of the real-world lab-los scene [Mr. Virgil]: 5 robots with one tag each and a
# forward camera (anonymous bearings), no anchors, moving fast on a shared figure-eight in an
# open 15 x 4 x 1 m lab; real-radio ranging bias.
description: 5 robots, 1 tag, bearings, no anchors, fast figure-eight, open 15 x 4 x 1 m lab
env:
  num_robots: 5
  world: {width: 15.0, depth: 4.0, ceiling: 1.0}
  robot: {kind: ground, drive: unicycle, radius: 0.15, max_speed: 1.5, max_yaw_rate: 3.0,
          max_accel: 4.0, num_tags: 1, tag_z: 0.3}
  anchors: {count: 0}
  uwb: {noise_std: 0.08, bias_mean: 0.25, bias_std: 0.1, drift_std: 0.03, dropout: 0.03,
        outlier_prob: 0.003, outlier_max: 20.0}
  camera: {enabled: true, fov_h_deg: 180.0, fov_v_deg: 60.0, max_range: 10.0, noise_deg: 0.5,
           miss_prob: 0.05, clutter_rate: 0.2, max_detections: 8, height: 0.2}
  task: {name: formation, shape: grid, spacing: 0.8}
trajectory: {kind: figure8, fast: true, size: 0.85, margin: 0.5}
splits:
  finetune: {seed: 5001, frames: 150}
  test: {seed: 5002, frames: 400}
