# ARBeT baseline (issue 10): autoregressive transformer over directional-step tokens (8 compass steps
# on a 0.25 m grid, a MARK token closing each waypoint, BPE merges learned on the train split and stored
# in the run): `drivebet train --config configs/arbet.yaml --data SAMPLES --out RUN`. Same optimiser and
# step budget as configs/vqbet.yaml's stage 2; the BPE fit replaces stage 1.
model: arbet
encoder:
  hidden: 128
  objects: pooled          # one masked-max token over all objects (tokens: one per object, ~4x slower)
  use_command: false       # true: a command token (keep / left / right / free); the samples' command is
                           # hindsight (the ego's future lane), so training drops it to free
                           # (train.command_dropout) and closed loop hands over free (docs/training.md)
  command_free: true       # the vocabulary holds free (the planner decides); false: keep/left/right only
  dropout: 0.0
arbet:
  cell: 0.25
  merges: 1024
  max_tokens: 32
  trunk:
    n_layer: 6
    n_head: 6
    n_embd: 120
    dropout: 0.1
  temperature: 0.7         # sampling temperature at plan(temperature=1)
train:
  seed: 0
  # threads, precision: their defaults, as configs/vqbet.yaml (tests check the train sections agree)
  batch_size: 256
  steps: 6000
  lr: 0.0005
  min_lr_ratio: 0.05
  warmup_steps: 100
  weight_decay: 0.01
  betas: [0.9, 0.95]
  grad_clip: 1.0
  checkpoint_every: 250
  val_every: 0             # once per epoch
  val_limit: 4096
  progress: true
  command_dropout: 0.5     # with encoder.use_command: P(a sample's hindsight command -> free), per (seed, step)
