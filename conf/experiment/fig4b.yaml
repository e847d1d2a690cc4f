# @package _global_
# Fig. 4b: model-based PI-REPS (docs/algorithm.md §4) on the double-link swing-up, σ_w = √0.5.
# The paper's protocol: 25 initial real episodes, 5 per iteration, 1000 virtual rollouts per
# update; 56 iterations = 300 real episodes (train/samples counts them: plot with --x samples).
# The model is a bootstrap ensemble of five MLPs over all time steps (algorithm/model=ensemble,
# docs/model_based.md), with three PI-REPS updates per model fit: the paper's time-varying
# linear models cannot fit the states' spread at this noise level (experiment/fig4b_linear).
# Full protocol (10 seeds):  pireps-train +experiment=fig4b
# Quick (3 seeds):           pireps-train +experiment=quick/fig4b
# Plot:  python tools/plot_experiment.py multirun/fig4b/<date_time> --x samples
defaults:
  - base/sweep
  - override /algorithm: pireps_model_based
  - override /algorithm/model: ensemble
  - _self_
iterations: 56
eval_every: 5
algorithm:
  updates_per_fit: 3
hydra:
  sweeper:
    params:
      seed: range(0,10)
