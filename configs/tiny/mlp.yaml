# The MLP regression baseline, small enough to train in seconds: for tests and smoke runs.
model: mlp
encoder:
  hidden: 32
mlp:
  token_dim: 16
  hidden: 64
  layers: 2
  dropout: 0.0
  loss: l1
train:
  threads: 1
  batch_size: 64
  steps: 150
  lr: 0.003
  warmup_steps: 10
  checkpoint_every: 100
  val_every: 50
  val_limit: 256
  progress: false
