# A bootstrap ensemble of MLPs, one model for all time steps (pireps_torch.dynamics.ensemble;
# docs/model_based.md). Keys are EnsembleModelLearner's constructor arguments.
_target_: pireps_torch.algorithms.models.EnsembleModelLearner
members: 5                # E MLPs, each on its own bootstrap resample; virtual trajectory i follows member i mod E
hidden: 128               # width of both hidden layers
initial_steps: 2000       # Adam minibatches of the first fit
steps: 300                # ... of each later fit, warm-started from the previous weights
batch_size: 256
learning_rate: 1.0e-03
angle_dims: ${oc.select:task.num_links,0}  # leading state entries seen as (sin, cos): a swing-up task's joint angles
noise_scale: 1.0          # virtual process noise = this × the residual RMS of each state entry (0: the members only)
