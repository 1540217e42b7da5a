# The 10-minute schedule (cocarry train --config fast). A higher learning rate decayed along a
# cosine to 2 % of itself, so the run ends annealed, and the reconstruction weighted 4x the
# default against the KL, so the latent keeps carrying the team's intent. What it gives on the
# default dataset, against the shipped checkpoint: the docstring of cocarry.models.training.
# Keys not set here keep the defaults.
lr: 4.0e-3
lr_schedule: cosine
epochs: 16
beta_cycles: 2
recon_weight: 40.0
