# DiTFlow baseline (issue 10): flow-matching diffusion transformer over the 12 waypoints, same encoder
# and samples as VQ-BeT: `drivebet train --config configs/ditflow.yaml --data SAMPLES --out RUN`.
# Same optimiser and step budget as configs/vqbet.yaml's stage 2 (no stage 1). Plan with 10 Euler steps
# by default; `Planner.load(RUN).model.steps = 100` (or --set ditflow.steps=100 at training) for 100.
model: ditflow
encoder:
  hidden: 128
  objects: pooled          # one masked-max token over all objects (tokens: one per object, ~4x slower)
  use_command: false       # true: a command token (keep / left / right / free); the samples' command is
                           # hindsight (the ego's future lane), so training drops it to free
                           # (train.command_dropout) and closed loop hands over free (docs/training.md)
  command_free: true       # the vocabulary holds free (the planner decides); false: keep/left/right only
  dropout: 0.0
ditflow:
  trunk:
    n_layer: 6
    n_head: 6
    n_embd: 120
    dropout: 0.1
  time_features: 64
  steps: 10                # Euler steps at plan time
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
