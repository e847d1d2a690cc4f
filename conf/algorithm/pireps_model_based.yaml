# Model-based PI-REPS (docs/algorithm.md §4, paper §4.1 / Fig. 4b): a learned model of the system
# (algorithm/model: linear, the paper's time-varying linear-Gaussian models, or ensemble, an
# MLP ensemble), a full PI-REPS (algorithm.pireps: every key of algorithm/pireps_paper) on virtual
# rollouts from it. Each iteration (= one model fit) collects real rollouts (initial_rollouts
# at the first, rollouts_per_iteration after); train/samples counts them.
# Keys are PIREPSModelBased's constructor arguments.
#   pireps-train algorithm=pireps_model_based algorithm/model=ensemble algorithm.pireps.time_pooling=2
defaults:
  - pireps_paper@pireps   # the inner PI-REPS, algorithm/pireps_paper under algorithm.pireps
  - model: linear         # the model learner, algorithm/model/<name> under algorithm.model
  - _self_
_target_: pireps_torch.algorithms.model_based.PIREPSModelBased
pireps:
  num_samples: 1000       # virtual trajectories per PI-REPS update (paper: 1000)
initial_rollouts: 25      # real trajectories before the first update (paper: 25)
rollouts_per_iteration: 5 # real trajectories per later iteration (paper: 5)
updates_per_fit: 1        # PI-REPS updates per model fit, each on fresh virtual rollouts
torque_limit: ${oc.select:task.torque_limit,null}  # ũ is saturated at ± this before the model (the real actuators'); null: no saturation
state_margin: null        # clip virtual states to the real data's range per step ± this fraction; null: off
seed: ${seed}             # virtual rollouts (and the model's training) follow the run's seed
