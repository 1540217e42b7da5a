# Fine-tuning for the samples' spread (cocarry train --config energy): start from the shipped
# model and train a few epochs on the ELBO plus the energy score of two free runs. The squared
# error of one sampled run, which the preset `rollout` trains on, also charges the samples'
# spread: that preset's model's futures changed speed about 2.5 times less than the
# demonstrations do over 3 s. The energy score is a proper score and does not narrow them.
# The shipped model is this preset run on the default dataset (cocarry data build --seed 0)
# from the checkpoint shipped before it (git eb1c729); its meta records that one's under
# "init". Measurements: docs/experiments.md. Keys not set here keep the defaults; pass
# init: RUN to fine-tune your own run.
init: default
rollout_weight: 5.0
rollout_score: energy
epochs: 4
lr: 3.0e-4
lr_schedule: cosine
lr_floor: 0.05
beta_cycles: 1
beta_ramp: 0.001
