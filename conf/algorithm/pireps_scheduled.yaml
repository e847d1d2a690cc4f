# Step-based PI-REPS with a schedule of N and ε over the iterations (beyond the paper,
# docs/defaults.md): num_samples / kl_bound up to iteration schedule_from, the final
# values from schedule_to on, linear in between. Keys are ScheduledPIREPS's arguments
# (PIREPS's and the schedule's); with every final null and centred_pooling off it is
# algorithm/pireps_paper.
defaults:
  - pireps_paper
  - _self_
_target_: pireps_torch.algorithms.ScheduledPIREPS
num_samples_final: null   # N from schedule_to on (null: num_samples throughout)
kl_bound_final: null      # ε from schedule_to on (null: kl_bound throughout)
schedule_from: 1          # last iteration at the initial N and ε
schedule_to: 1            # first iteration at the final N and ε
centred_pooling: false   # with time_pooling: pool each step's deviations from its own weighted means (docs/defaults.md)
raw_pooled_covariance: false  # with centred_pooling: the exploration covariance from the raw pooled samples
time_pooling_final: null      # h from iteration pooling_switch on (null: time_pooling throughout)
centred_pooling_final: null   # centred_pooling from pooling_switch on (null: centred_pooling throughout)
pooling_switch: 1             # first iteration at the final pooling
