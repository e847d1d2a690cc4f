# @package _global_
# Fig. 4a: the control noise σ_w (task.noise_std; Σ_u = σ_w² I, Σ_ε = Σ_u/dt), double link,
# step-based, N = 800. The values of the authors' scripts and of the paper's text (√0.5).
# The paper: good policies at every noise level; the return is lower at low noise because
# the control cost R = λΣ_ε⁻¹ is higher.
# Full protocol (6 values × 10 seeds × 100 iterations):  pireps-train +experiment=fig4a
# Quick (σ_w ∈ {0.05, 0.25, √0.5}, 3 seeds, 100 iterations):  pireps-train +experiment=quick/fig4a
defaults:
  - base/sweep
  - override /algorithm: pireps_paper   # the paper's PI-REPS, whatever the default job uses
  - _self_
iterations: 100
eval_every: 5
hydra:
  sweeper:
    params:
      task.noise_std: 0.025,0.05,0.1,0.25,0.5,0.7071067811865476
      seed: range(0,10)
