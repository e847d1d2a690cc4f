# @package _global_
# experiment/fig4b_linear with 3 seeds (full: 10), all else as the full protocol.
defaults:
  - /experiment/fig4b_linear
  - /experiment/base/quick
  - _self_
