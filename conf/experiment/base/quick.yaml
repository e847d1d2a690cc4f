# @package _global_
# The quick variant of a figure experiment (fits a 2-core machine): 3 seeds instead of 10.
# experiment/quick/<figure> is experiment/<figure> plus this, plus, where the full sweep is
# too large, a subset of its values.
hydra:
  sweeper:
    params:
      seed: range(0,3)
