# PI-REPS without features (θ ≡ 0; only the temperature η is optimised).
defaults:
  - pireps
  - _self_
use_features: false
