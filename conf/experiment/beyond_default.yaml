# @package _global_
# Beyond the paper, comparison 1 (docs/beyond.md): the default task (double link, σ_w = √0.5),
# paper-faithful PI-REPS beside algorithm=pireps_pooled (time pooling of the fit, no entropy
# bound) on the same seeds, N = 800 and 400 iterations (≈ 3.5 min per job here).
# Run (6 jobs, one after another):  OMP_NUM_THREADS=1 pireps-train +experiment=beyond_default
# The N = 2400 comparison of docs/beyond.md:  ... +experiment=beyond_default algorithm.num_samples=2400 iterations=300
# Plot:  python tools/plot_experiment.py multirun/beyond_default/<date_time> --x both --out docs/figures/beyond_default
iterations: 400
eval_every: 10
progress: false
algorithm:
  num_samples: 800
hydra:
  mode: MULTIRUN
  sweep:
    dir: multirun/beyond_default/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      algorithm: pireps,pireps_pooled
      seed: 0,1,2
