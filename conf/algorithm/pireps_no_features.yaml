# PI-REPS without features (θ ≡ 0; only the temperature η is optimised).
defaults:
  - pireps_paper
  - _self_
use_features: false
