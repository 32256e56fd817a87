# Counterpart of the real-world tunnel2 "drive" scene: a ground vehicle with 4 tags drives up and
# down a 120 x 6 x 3 m tunnel lined with 13 anchors on alternating walls and heights.
description: single ground robot, 4 tags, 13 anchors along a 120 x 6 x 3 m tunnel
env:
  num_robots: 1
  world: {width: 120.0, depth: 6.0, ceiling: 3.0}
  robot: {kind: ground, drive: unicycle, radius: 0.35, max_speed: 1.5, max_yaw_rate: 1.5,
          max_accel: 2.0, num_tags: 4, tag_radius: 0.3, tag_z: 0.4, tag_dz: 0.2}
  anchors:
    count: 13
    layout: explicit
    positions: [[-57.0, -2.8, 0.5], [-47.5, 2.8, 2.5], [-38.0, -2.8, 0.5], [-28.5, 2.8, 2.5],
                [-19.0, -2.8, 0.5], [-9.5, 2.8, 2.5], [0.0, -2.8, 0.5], [9.5, 2.8, 2.5],
                [19.0, -2.8, 0.5], [28.5, 2.8, 2.5], [38.0, -2.8, 0.5], [47.5, 2.8, 2.5],
                [57.0, -2.8, 0.5]]
  uwb: {noise_std: 0.07, bias_mean: 0.2, bias_std: 0.1, drift_std: 0.03, dropout: 0.05,
        outlier_prob: 0.003, max_range: 35.0}
  camera: {enabled: false}
  task: {name: navigation, goal_margin: 10.0}
trajectory: {kind: lawnmower, speed: 0.7, size: 0.95, lanes: 2}
splits:
  finetune: {seed: 3001, frames: 150}
  test: {seed: 3002, frames: 400}
