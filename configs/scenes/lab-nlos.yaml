# Counterpart of the real-world lab-nlos scene [Mr. Virgil]: the lab-los setup with three tall
# boxes down the middle of the 15 x 4 x 1 m lab, so ranges go NLOS and bearings get occluded;
# fast random legs through the free space.
description: 5 robots, 1 tag, bearings, no anchors, fast waypoints among boxes (NLOS), 15 x 4 m
env:
  num_robots: 5
  world:
    width: 15.0
    depth: 4.0
    ceiling: 1.0
    obstacles:
      - {center: [-4.0, 0.0], size: [1.0, 0.8], height: 1.5}
      - {center: [0.5, 0.4], size: [0.8, 0.8], height: 1.5}
      - {center: [4.5, -0.3], size: [1.2, 0.7], angle_deg: 20.0, height: 1.5}
  robot: {kind: ground, drive: unicycle, radius: 0.15, max_speed: 1.5, max_yaw_rate: 3.0,
          max_accel: 4.0, num_tags: 1, tag_z: 0.3}
  anchors: {count: 0}
  uwb: {noise_std: 0.08, bias_mean: 0.25, bias_std: 0.1, drift_std: 0.03, dropout: 0.03,
        outlier_prob: 0.003, outlier_max: 20.0, nlos_median: 0.4, nlos_dropout: 0.25}
  camera: {enabled: true, fov_h_deg: 180.0, fov_v_deg: 60.0, max_range: 10.0, noise_deg: 0.5,
           miss_prob: 0.05, clutter_rate: 0.3, max_detections: 8, height: 0.2}
  task: {name: formation, shape: grid, spacing: 0.8}
trajectory: {kind: waypoints, fast: true, margin: 0.4, min_leg: 3.0}
splits:
  finetune: {seed: 6001, frames: 150}
  test: {seed: 6002, frames: 300}
