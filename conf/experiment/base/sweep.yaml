# @package _global_
# What every experiment shares (each extends this in its defaults list): a multirun without
# the progress bar, into multirun/<experiment>/<date_time> (e.g. multirun/quick/fig1a/…).
progress: false
hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun/${hydra.runtime.choices.experiment}/${now:%Y-%m-%d_%H-%M-%S}
