# Fine-tuning in the paper's recurrence (cocarry train --config rollout): start from the shipped
# model and train a few epochs on the ELBO plus the free-running error, in which the model's
# predictions replace its inputs after H steps. Trained on the ELBO alone, the model's futures
# speed up by about a third over 3 s; this makes them keep the demonstrations' pace. This
# preset run on the default dataset (cocarry data build --seed 0) from the checkpoint shipped
# before it (git 15838bd, src/cocarry/checkpoints/vrnn_default.pt) was the shipped model until
# the preset `energy` fine-tuned it further (git eb1c729 has it). Measurements:
# docs/experiments.md. Keys not set here keep the defaults; pass init: RUN to fine-tune your own
# run.
init: default
rollout_weight: 1.0
epochs: 8
lr: 3.0e-4
lr_schedule: cosine
lr_floor: 0.05
beta_cycles: 1
beta_ramp: 0.001
