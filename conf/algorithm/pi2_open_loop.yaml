# Iterative PI control, open loop (docs/algorithm.md §3): the PI² weights with K_t ≡ 0, a mean
# control and a covariance per step. Needs the open-loop policy, which a config in this group
# cannot select (Hydra resolves the policy group before this one); run it as
#   pireps-train algorithm=pi2_open_loop policy=linear_gaussian_open_loop
# or  pireps-train +experiment/method=pi2_open_loop
# A policy with feedback is refused at the first update.
defaults:
  - pi2_feedback
  - _self_
open_loop: true
