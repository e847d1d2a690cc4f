# Model-based PI-REPS (ALGORITHM.md §4, paper §4.1 / Fig. 4b): a learned model (the paper's
# time-varying linear-Gaussian models, or an MLP ensemble), PI-REPS on virtual rollouts from
# it. Each iteration (= one model fit) collects real rollouts (initial_episodes at the first,
# num_samples after); train/samples counts them. Keys are PIREPSModelBased's constructor arguments.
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
model: linear             # linear: per-step linear-Gaussian models (paper) | ensemble: bootstrap MLP ensemble
ridge: 1.0e-06            # relative ridge of the model fit (linear)
time_bandwidth: 0.0       # kernel std (steps) over neighbouring steps; 0: per step only (linear)
forgetting: 1.0           # weight γ^age of a batch collected age iterations ago (linear)
model_noise_scale: 1.0    # virtual process noise = this × the fit's residual std
state_margin: null        # clip virtual states to the real data's range per step ± this fraction; null: off
saturate: true            # clip ũ to the actuators' torque limit before the model
seed: ${seed}             # virtual rollouts (and the ensemble's training) follow the run's seed
# model=ensemble only (pireps_torch.dynamics.ensemble; docs/model_based.md):
ensemble_members: 5       # E MLPs, each on its own bootstrap resample; virtual trajectory i follows member i mod E
ensemble_hidden: 128      # width of both hidden layers
ensemble_initial_steps: 2000  # Adam minibatches of the first fit
ensemble_steps: 300       # ... of each later fit, warm-started from the previous weights
ensemble_batch_size: 256
ensemble_learning_rate: 1.0e-03
angle_dims: null          # leading state entries seen as (sin, cos); null: the task's joint angles
