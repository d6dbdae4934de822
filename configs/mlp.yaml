# The MLP regression baseline (AD-MLP analogue) on the same encoded features as VQ-BeT:
# `drivebet train --config configs/mlp.yaml --data SAMPLES --out RUN`; load it with Planner.load(RUN).
model: mlp
encoder:
  hidden: 128
  objects: tokens
  use_command: false       # true: a command token (keep / left / right / free); the samples' command is
                           # hindsight (the ego's future lane), so training drops it to free
                           # (train.command_dropout) and closed loop hands over free (docs/training.md)
  command_free: true       # the vocabulary holds free (the planner decides); false: keep/left/right only
  dropout: 0.0
mlp:
  token_dim: 64
  hidden: 512
  layers: 3
  dropout: 0.1
  loss: l1                 # l1 or l2 (l2 regresses to the mean of the modes)
train:
  seed: 0
  threads: 1               # intra-op threads: a number gives the same bits on any machine; auto (opt-in)
                           # follows other jobs' load and changes the last bits (drivebet.cpu)
  precision: auto          # bf16 autocast in stage 2 where the CPU has bf16 matrix hardware (AMX, AVX-512 BF16);
                           # on CUDA bf16 where the GPU has it, else fp16 with a gradient scaler
  device: auto             # cuda when torch sees a GPU, else cpu (data-parallel: one GPU per process)
  batch_size: 256
  steps: 4000
  lr: 0.001
  min_lr_ratio: 0.05
  warmup_steps: 200
  weight_decay: 0.01
  betas: [0.9, 0.95]
  grad_clip: 1.0
  checkpoint_every: 500
  val_every: 0
  val_limit: 4096
  progress: true
  command_dropout: 0.5     # with encoder.use_command: P(a sample's hindsight command -> free), per (seed, step)
