# Quad-link swing-up (docs/algorithm.md §5): the double link's settings with four links and
# |u| ≤ 20 N·m. Keys are SwingUpTask's constructor arguments.
defaults:
  - double_link
  - _self_
num_links: 4
torque_limit: 20.0
