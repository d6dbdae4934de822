# A VQ-BeT that trains in seconds: for tests and smoke runs, not for results.
model: vqbet
encoder:
  hidden: 32
  objects: tokens          # the default is pooled; tiny runs exercise the per-object path
rvq:
  num_quantizers: 2
  residual: none           # tiny runs tokenise the chunk itself in the ego frame (the default: cv, lane)
  frame: ego
  codebook_size: 8
  latent_dim: 8
  hidden: 64
  layers: 1
gpt:
  n_layer: 2
  n_head: 2
  n_embd: 32
  dropout: 0.0
heads:
  hidden: 64
train:
  threads: 1
  batch_size: 64
  rvq_steps: 150
  rvq_lr: 0.003
  steps: 150
  lr: 0.003
  warmup_steps: 10
  checkpoint_every: 100
  val_every: 50
  val_limit: 256
  progress: false
