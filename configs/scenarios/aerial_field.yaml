# Aerial robots (planar dynamics + altitude channel) over a 20 x 20 x 4 m field, 6 anchors.
num_robots: 6
max_steps: 400
world:
  width: 20.0
  depth: 20.0
  ceiling: 4.0
robot:
  kind: aerial
  drive: holonomic
  max_speed: 1.5
  z_min: 0.5
  z_max: 3.5
  num_tags: 4
anchors:
  count: 6
  heights: [0.3, 3.5]
camera:
  fov_v_deg: 90.0
task:
  name: formation
  shape: circle
  spacing: 1.5
