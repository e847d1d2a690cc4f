# @package _global_
# experiment/fig4b with 3 seeds (full: 10), all else as the full protocol.
defaults:
  - /experiment/fig4b
  - /experiment/base/quick
  - _self_
