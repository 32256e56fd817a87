# Open field with 8 perimeter anchors at two heights and a few boxes; navigation by default.
num_robots: 8
max_steps: 400
world:
  width: 20.0
  depth: 20.0
  ceiling: 3.0
  obstacles:
    - {center: [3.0, 2.0], size: [1.5, 1.5]}
    - {center: [-4.0, -3.0], size: [2.0, 1.0], angle_deg: 30.0}
    - {center: [-2.0, 5.0], size: [1.0, 3.0]}
robot:
  kind: ground
  drive: unicycle
  num_tags: 2
anchors:
  count: 8
  layout: perimeter
  heights: [0.5, 2.5]
task:
  name: navigation
