# Local sweeps in which every job is a process of its own (pip install 'pireps_torch[slurm]'):
#   pireps-train --multirun hydra/launcher=isolated seed=0,1,2,3
# hydra-submitit-launcher's local executor: a job that is killed (kill -9, out of memory)
# stops only itself; the others run to the end. All jobs of a batch start at once: cap how
# many run together with hydra.sweeper.max_batch_size=<cores>. Repeating the command with
# the same hydra.sweep.dir continues every unfinished job from its checkpoint (resume=auto).
defaults:
  - submitit_local  # the plugin's schema and defaults (hydra/launcher/submitit_local)
  - _self_

timeout_min: 10080  # the local executor kills a job after this; a week, not the plugin's hour
cpus_per_task: 1
