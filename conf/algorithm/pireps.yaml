# The default algorithm of pireps-train: for now exactly the paper's step-based PI-REPS
# (algorithm/pireps_paper, docs/algorithm.md §2).
defaults:
  - pireps_paper
  - _self_
