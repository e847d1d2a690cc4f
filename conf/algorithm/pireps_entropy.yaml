# Step-based PI-REPS with a bound on the entropy loss of the exploration per update
# (beyond the paper, docs/beyond.md). Everything else as algorithm/pireps_paper.
defaults:
  - pireps_paper
  - _self_
entropy_loss_bound: 0.05  # γ: H(N(0, Σ_t)) may fall by at most γ nats per update (null: off, the paper)
