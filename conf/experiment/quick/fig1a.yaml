# @package _global_
# Quick variant of experiment/fig1a (fits a 2-core machine): 3 seeds (full: 10), all else as the full protocol.
defaults:
  - /experiment/fig1a
  - _self_
hydra:
  sweep:
    dir: multirun/quick/fig1a/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      seed: range(0,3)
