# @package _global_
# Beyond the paper, comparison 2 (docs/beyond.md): low control noise σ_w = 0.05, where the
# paper-faithful algorithm's exploration collapses below the noise; PI-REPS beside
# algorithm=pireps_beyond on the same seeds, N and iterations.
# Run (6 jobs, one after another):  OMP_NUM_THREADS=1 pireps-train +experiment=beyond_low_noise
# Plot:  python tools/plot_experiment.py multirun/beyond_low_noise/<date_time> --x both --out docs/figures/beyond_low_noise
defaults:
  - base/sweep
  - _self_
iterations: 300
eval_every: 10
task:
  noise_std: 0.05
algorithm:
  num_samples: 800
hydra:
  sweeper:
    params:
      algorithm: pireps_paper,pireps_beyond
      seed: 0,1,2
