# VQ-BeT planner, the default run: `drivebet train --data SAMPLES --out RUN`.
# Sized to train on the default dataset (tens of thousands of samples) in <= 20 min on 2 CPU cores;
# `drivebet bench model` prints the measured rate and the projected time of this config.
model: vqbet
encoder:
  hidden: 128
  objects: pooled          # one masked-max token over all objects (tokens: one per object, ~4x slower)
  use_command: false       # true: a command token (keep / left / right / free); the samples' command is
                           # hindsight (the ego's future lane), so training drops it to free
                           # (train.command_dropout) and closed loop hands over free (docs/training.md)
  command_free: true       # the vocabulary holds free (the planner decides); false: keep/left/right only
  dropout: 0.0
rvq:
  num_quantizers: 3        # with cv + lane: braking and off-centre chunks reconstruct 2x closer than with 2 (README)
  codebook_size: 16
  latent_dim: 32
  hidden: 256
  layers: 2
  ema_decay: 0.95
  commitment: 0.25
  dead_code_threshold: 0.5
  residual: cv             # tokens for the chunk minus the constant-velocity chunk (none: the chunk itself)
  frame: lane              # ... in the ego's lane frame: a keep-lane chunk ends at y = 0 whatever the offset now
gpt:
  n_layer: 6
  n_head: 6
  n_embd: 120
  dropout: 0.1
heads:
  hidden: 256
  focal_gamma: 2.0
  primary_weight: 1.0
  secondary_weight: 0.5
  offset_weight: 5.0
  sequential: true
train:
  seed: 0
  threads: 1               # intra-op threads: a number gives the same bits on any machine; auto (opt-in)
                           # follows other jobs' load and changes the last bits (drivebet.cpu)
  precision: auto          # bf16 autocast in stage 2 where the CPU has bf16 matrix hardware (AMX, AVX-512 BF16);
                           # on CUDA bf16 where the GPU has it, else fp16 with a gradient scaler
  device: auto             # cuda when torch sees a GPU, else cpu (data-parallel: one GPU per process)
  batch_size: 256
  rvq_steps: 2000
  rvq_lr: 0.001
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
