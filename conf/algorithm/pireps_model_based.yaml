# Model-based PI-REPS (ALGORITHM.md §4, paper §4.1 / Fig. 4b): learned time-varying
# linear-Gaussian models, PI-REPS on virtual rollouts from them. Each iteration (= one model
# fit) collects real rollouts (initial_episodes at the first, num_samples after);
# train/samples counts them. Keys are PIREPSModelBased's constructor arguments.
_target_: pireps_torch.algorithms.model_based.PIREPSModelBased
initial_episodes: 25      # real trajectories before the first update (paper: 25)
num_samples: 5            # real trajectories per later iteration (paper: 5)
virtual_samples: 1000     # virtual trajectories per PI-REPS update (paper: 1000)
virtual_updates: 1        # PI-REPS updates per model fit, each on fresh virtual rollouts
kl_bound: 0.9             # ε per PI-REPS update
weighting: step           # step | episode
use_features: true
dual_solver: newton
dual_max_iterations: 200
dual_tolerance: 1.0e-08
dual_check_tolerance: 1.0e-06
ridge: 1.0e-06            # relative ridge of the model fit
time_bandwidth: 0.0       # kernel std (steps) over neighbouring steps; 0: per step only
forgetting: 1.0           # weight γ^age of a batch collected age iterations ago
model_noise_scale: 1.0    # virtual process noise = this × the fit's residual std
state_margin: null        # clip virtual states to the real data's range per step ± this fraction; null: off
saturate: true            # clip ũ to the actuators' torque limit before the model
seed: ${seed}             # virtual rollouts follow the run's seed
