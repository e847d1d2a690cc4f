# Step-based PI-REPS with two options beyond the paper (docs/beyond.md): a bound on the
# entropy loss of the exploration per update, and a fit of each step's policy that pools
# the weighted samples of the neighbouring steps. Everything else as algorithm/pireps_paper; the
# dual is the paper's, its identities checked after every solve.
defaults:
  - pireps_paper
  - _self_
entropy_loss_bound: 0.05  # γ: H(N(0, Σ_t)) may fall by at most γ nats per update (null: off, the paper)
time_pooling: 2           # h: step t is fitted to steps t−h … t+h, triangular kernel (0: the paper)
