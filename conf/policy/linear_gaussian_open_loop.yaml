# Open-loop controls: the time-varying linear-Gaussian policy with K_t ≡ 0 (iterative PI
# control, docs/algorithm.md §3). `algorithm=pi2_open_loop` selects it.
defaults:
  - linear_gaussian
  - _self_
feedback: false
