# @package _global_
# experiment/fig1a with 3 seeds (full: 10), all else as the full protocol.
defaults:
  - /experiment/fig1a
  - /experiment/base/quick
  - _self_
