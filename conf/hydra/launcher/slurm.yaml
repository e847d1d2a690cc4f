# SLURM sweeps with hydra-submitit-launcher (pip install 'pireps_torch[slurm]'):
#   pireps-train --multirun hydra/launcher=slurm hydra.launcher.partition=gpu seed=0,1,2,3
# One SLURM job per sweep job (a job array). Near the time limit SLURM signals the job
# (signal_delay_s before it); submitit requeues it, up to max_num_timeout times, and the
# requeued job, with the same config and output directory, continues from its last
# checkpoint.pt (resume=auto, the default). Only the iterations since that checkpoint are
# redone, so keep checkpoint_every small against the time limit.
defaults:
  - submitit_slurm  # the plugin's schema and defaults (hydra/launcher/submitit_slurm)
  - _self_

timeout_min: 240          # per job (each requeue gets this again)
signal_delay_s: 120       # warn this long before the limit
max_num_timeout: 20       # requeues on timeout; preemptions requeue without limit
nodes: 1
tasks_per_node: 1         # PI-REPS is single-process; scale out with more jobs, not tasks
cpus_per_task: 4
mem_gb: 8
gpus_per_node: null       # e.g. 1, with device=cuda
partition: null           # your cluster's partition, e.g. hydra.launcher.partition=cpu
account: null
array_parallelism: 256    # at most this many jobs of the sweep run at once
# Math threads per job = the CPUs SLURM gave it.
setup:
  - export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK
