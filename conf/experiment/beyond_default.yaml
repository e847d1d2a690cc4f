# @package _global_
# Beyond the paper, comparison 1 (docs/beyond.md): the default task (double link, σ_w = √0.5),
# paper-faithful PI-REPS (algorithm=pireps_paper) beside algorithm=pireps_pooled (time pooling of the fit, no entropy
# bound) on the same seeds, N = 800 and 400 iterations (≈ 3.5 min per job here).
# Run (6 jobs, one after another):  OMP_NUM_THREADS=1 pireps-train +experiment=beyond_default
# The N = 2400 comparison of docs/beyond.md:  ... +experiment=beyond_default algorithm.num_samples=2400 iterations=300
# Plot:  python tools/plot_experiment.py multirun/beyond_default/<date_time> --x both --out docs/figures/beyond_default
defaults:
  - base/sweep
  - _self_
iterations: 400
eval_every: 10
algorithm:
  num_samples: 800
hydra:
  sweeper:
    params:
      algorithm: pireps_paper,pireps_pooled
      seed: 0,1,2
