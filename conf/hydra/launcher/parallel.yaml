# Local parallel sweeps with hydra-joblib-launcher (pip install 'pireps_torch[joblib]'):
#   pireps-train --multirun hydra/launcher=parallel seed=0,1,2,3
# Each job runs in its own process; a job that fails is recorded as failed and the others
# go on. joblib's loky workers cap each job's math threads at cores / n_jobs.
defaults:
  - joblib          # the plugin's schema and defaults (hydra/launcher/joblib)
  - _self_

n_jobs: -1          # concurrent jobs; -1: one per CPU core
prefer: processes
verbose: 0
