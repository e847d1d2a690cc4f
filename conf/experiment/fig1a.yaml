# @package _global_
# Fig. 1a: the four methods on the double-link swing-up at equal samples (N = 800):
# PI-REPS, PI-REPS without features, PI² / PoWER with feedback, iterative PI control open loop.
# Full protocol (4 methods × 10 seeds × 100 iterations):  pireps-train +experiment=fig1a
# Quick (3 seeds):                                        pireps-train +experiment=quick/fig1a
# Plot:  python tools/plot_experiment.py multirun/fig1a/<date_time>
defaults:
  - base/sweep
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      # A method is an algorithm and its policy (experiment/method/*.yaml): the open-loop
      # baseline needs the policy without feedback.
      +experiment/method: pireps,pireps_no_features,pi2_feedback,pi2_open_loop
      seed: range(0,10)
