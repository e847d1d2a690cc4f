# pireps-train: the default job is step-based PI-REPS with time pooling on the double-link
# swing-up (algorithm/pireps, docs/defaults.md: ε = 0.9, σ_w = √0.5, 150 iterations, N = 800
# then 1600 for the last 50, an evaluation every 50). The paper's setting: algorithm=pireps_paper iterations=100 eval_every=10.
defaults:
  - task: double_link
  - algorithm: pireps
  - policy: linear_gaussian
  - _self_

seed: 0                 # training stream; evaluation uses seed + 1000003
iterations: 150         # policy updates
eval_every: 50          # evaluate the mean policy every k iterations (and at 0 and the end)
eval_samples: 1000      # fresh noisy rollouts per evaluation
checkpoint_every: 10    # write checkpoint.pt every k iterations (and at the end)
average_from: null      # from iteration k on, evaluate and keep the running mean of the policy
                        #   over the iterations (Polyak averaging; docs/quad_link.md). null: off
device: cpu             # cpu | cuda | cuda:N
dtype: float64          # float64 | float32 (rollouts and policy; the dual is always float64)
threads: auto           # math threads: auto (no more than the CPUs this job may use and its
                        #   share beside other jobs; one per 20 000 samples, so one at the
                        #   default N; docs/performance.md) | an integer: exactly that many
progress: true          # tqdm progress bar
shards: null            # data-parallel runs: sample shards S (null: one per process; docs/parallel.md)
resume: auto            # auto: continue this run's directory if it holds a checkpoint (a requeued
                        #   cluster job, a repeated command) | <run dir>: continue that run in
                        #   place | null: always start afresh (refuses to overwrite a checkpoint)

hydra:
  run:
    # resume=<run dir> continues that directory; otherwise a new one per run.
    dir: ${pireps_run_dir:${resume},'outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}'}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  output_subdir: ${pireps_rank_zero:.hydra}   # .hydra/ from process 0 of a data-parallel run only
  job:
    chdir: false
  callbacks:
    validate_config:    # checks every value before Hydra creates a directory (exit code 2)
      _target_: pireps_torch.cli.ValidateConfig
