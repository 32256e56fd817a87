# A 40 x 4 m corridor with pillars and 10 anchors along its walls (a small tunnel); ground
# robots with 4 tags each drive it end to end.
num_robots: 4
max_steps: 600
world:
  width: 40.0
  depth: 4.0
  ceiling: 3.0
  obstacles:
    - {center: [-10.0, 1.4], size: [0.6, 0.6]}
    - {center: [0.0, -1.4], size: [0.6, 0.6]}
    - {center: [10.0, 1.4], size: [0.6, 0.6]}
robot:
  kind: ground
  drive: unicycle
  num_tags: 4
  tag_radius: 0.2
anchors:
  count: 10
  layout: perimeter
  inset: 0.2
  heights: [0.4, 2.6]
uwb:
  max_range: 25.0
camera:
  max_range: 10.0
task:
  name: navigation
  goal_margin: 10.0
