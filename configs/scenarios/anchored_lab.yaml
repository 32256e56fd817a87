# The cluttered lab with four UWB anchors on its walls: robots localize from tag-anchor and
# tag-tag ranges and anonymous camera bearings among random boxes (NLOS, occlusion).
num_robots: 4
max_steps: 400
world:
  width: 10.0
  depth: 10.0
  ceiling: 3.0
  random_obstacles: 4
  random_obstacle_size: [0.4, 1.0]
robot:
  kind: ground
  drive: unicycle
  radius: 0.15
  num_tags: 1
anchors:
  count: 4
camera:
  fov_h_deg: 120.0
  max_range: 6.0
  clutter_rate: 0.5
task:
  name: formation
  shape: wedge
  spacing: 0.8
  leader_speed: 0.25
