# PI² / PoWER weighting with the time-varying linear feedback fit (docs/algorithm.md §3):
# d_t ∝ exp(h (S_t − max S_t)/(max S_t − min S_t)) per step, then the PI-REPS fit.
# Keys are PI2's constructor arguments.
_target_: pireps_torch.algorithms.PI2
num_samples: 800          # N
pi2_h: 10.0               # h, the range-scaled temperature (PI² uses 10)
open_loop: false          # true: refuse a policy with feedback (see pi2_open_loop)
