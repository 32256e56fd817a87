# The cluttered lab scaled to a 20 x 20 m hall with 8 random boxes, no anchors: room for a
# 16-robot wedge (0.8 m spacing puts the outer slots 6.4 m to each side of the leader).
num_robots: 5
max_steps: 400
world:
  width: 20.0
  depth: 20.0
  ceiling: 3.0
  random_obstacles: 8
  random_obstacle_size: [0.4, 1.0]
robot:
  kind: ground
  drive: unicycle
  radius: 0.15
  num_tags: 1
anchors:
  count: 0
camera:
  fov_h_deg: 120.0
  max_range: 6.0
  clutter_rate: 0.5
task:
  name: formation
  shape: wedge
  spacing: 0.8
  leader_speed: 0.25
  feasible_turns: true  # the 16-robot wedge's outer slots are 9 m from the leader
