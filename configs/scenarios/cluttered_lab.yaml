# A 10 x 10 m lab without anchors: robots localize each other from UWB and anonymous camera
# bearings only, among random boxes that cause NLOS and occlusion. Formation by default.
num_robots: 5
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
