# The 10-minute schedule (cocarry train --config fast): it reaches the validation plateau of the
# default dataset in about 8.5 minutes on 2 cores. A higher learning rate decayed along a
# cosine to 2 % of itself, so the run ends annealed, and the reconstruction weighted 4x the
# default against the KL, so the latent keeps carrying the team's intent. Measurements: the
# docstring of cocarry.models.training. Keys not set here keep the defaults.
lr: 4.0e-3
lr_schedule: cosine
epochs: 56
beta_cycles: 2
recon_weight: 40.0
