# The 10-minute schedule (cocarry train --config fast). A higher learning rate decayed along a
# cosine to 2 % of itself, so the run ends annealed, and the reconstruction weighted 4x the
# default against the KL, so the latent keeps carrying the team's intent: short runs at the
# default weight ended with half the KL and planned worse. On the default dataset: 16 epochs,
# 9.4 minutes on 2 cores. With the planner: 115 of 120 sampled unseen-map episodes succeeded
# and 38 of 45 on the dataset's unseen scenarios (the shipped 40-epoch paper-schedule
# checkpoint: 113 and 42). Keys not set here keep the defaults.
lr: 4.0e-3
lr_schedule: cosine
epochs: 16
beta_cycles: 2
recon_weight: 40.0
