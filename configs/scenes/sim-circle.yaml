# Simulated counterpart of the paper's sim-circle test scene (circle1 category): one ground robot
# with one tag driving circles among 6 spatial anchors (two heights) in a 20 x 20 x 2 m field.
description: single robot, single tag, 6 spatial anchors, circles, open 20 x 20 x 2 m field
env:
  num_robots: 1
  world: {width: 20.0, depth: 20.0, ceiling: 2.0}
  robot: {kind: ground, drive: unicycle, radius: 0.2, max_speed: 1.0, max_yaw_rate: 2.0,
          num_tags: 1, tag_z: 0.3}
  anchors:
    count: 6
    layout: explicit
    positions: [[-9.0, -9.0, 0.3], [9.0, -9.0, 1.8], [9.0, 9.0, 0.3], [-9.0, 9.0, 1.8],
                [0.0, -9.5, 1.0], [0.0, 9.5, 1.4]]
  uwb: {noise_std: 0.05, bias_mean: 0.1, bias_std: 0.05, drift_std: 0.02, dropout: 0.02,
        outlier_prob: 0.002, max_range: 40.0}
  camera: {enabled: false}
  task: {name: navigation}
trajectory: {kind: circle, speed: 0.6, size: 0.6}
splits:
  finetune: {seed: 1001, frames: 150}
  test: {seed: 1002, frames: 400}
