# Counterpart of the real-world tunnel2 "fly" scene: an aerial robot with 4 tags flies the same
# 120 x 6 x 3 m tunnel (13 anchors), weaving over three lanes while climbing and descending.
description: single aerial robot, 4 tags, 13 anchors along a 120 x 6 x 3 m tunnel, varying z
env:
  num_robots: 1
  world: {width: 120.0, depth: 6.0, ceiling: 3.0}
  robot: {kind: aerial, drive: holonomic, radius: 0.25, max_speed: 1.2, max_yaw_rate: 2.0,
          max_vz: 0.6, z_min: 0.5, z_max: 2.6, num_tags: 4, tag_radius: 0.2, tag_z: 0.05,
          tag_dz: 0.1}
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
trajectory: {kind: lawnmower, speed: 0.7, size: 0.9, lanes: 3, z_amplitude: 0.9, z_period: 15.0}
splits:
  finetune: {seed: 4001, frames: 150}
  test: {seed: 4002, frames: 400}
