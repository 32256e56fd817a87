# A tiny corpus for tests: 3 small scenes x 2 trajectories x 12 frames.
name: tiny
seed: 7
scenes: 3
trajectories_per_scene: 2
frames: 12
generator:
  robots: [1, 4]
  tags: [1, 3]
  anchors: [0, 6]
  max_arena: 25.0
