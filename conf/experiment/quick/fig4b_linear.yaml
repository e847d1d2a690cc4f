# @package _global_
# Quick variant of experiment/fig4b_linear (fits a 2-core machine): 3 seeds (full: 10), all else as the full protocol.
defaults:
  - /experiment/fig4b_linear
  - _self_
hydra:
  sweep:
    dir: multirun/quick/fig4b_linear/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      seed: range(0,3)
