# @package _global_
# Fig. 4b: model-based PI-REPS (ALGORITHM.md §4) on the double-link swing-up, σ_w = √0.5.
# The paper's protocol: 25 initial real episodes, 5 per iteration, 1000 virtual rollouts per
# update from time-varying linear-Gaussian models; 56 iterations = 300 real episodes
# (train/samples counts them: plot with --x samples). The model settings here are the best
# found in docs/model_based.md (kernel over t ± 2 steps, forgetting 0.9 per iteration, three
# PI-REPS updates per model fit); they do not reach the paper's claim at this noise level.
# Full protocol (10 seeds):  pireps-train +experiment=fig4b
# Quick (3 seeds):           pireps-train +experiment=quick/fig4b
# Plot:  python tools/plot_experiment.py multirun/fig4b/<date_time> --x samples
defaults:
  - override /algorithm: pireps_model_based
iterations: 56
eval_every: 5
progress: false
algorithm:
  time_bandwidth: 2.0
  forgetting: 0.9
  virtual_updates: 3
hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun/fig4b/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      seed: range(0,10)
