# @package _global_
# Fig. 4b with the paper's model class: time-varying linear-Gaussian models, one per step
# (algorithm/model=linear), tuned as in docs/model_based.md (kernel over t ± 2 steps,
# forgetting 0.9 per iteration, three PI-REPS updates per model fit). It does not reach the
# paper's claim at σ_w = √0.5; experiment/fig4b (the MLP ensemble) does.
# Full protocol (10 seeds):  pireps-train +experiment=fig4b_linear
# Quick (3 seeds):           pireps-train +experiment=quick/fig4b_linear
defaults:
  - fig4b
  - override /algorithm/model: linear
  - _self_
algorithm:
  model:
    time_bandwidth: 2.0
    forgetting: 0.9
  updates_per_fit: 3
