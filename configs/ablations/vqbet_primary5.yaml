# VQ-BeT ablation (issue 10): the official code's loss weighting: primary code 5x, secondary 0.5x (default 1x / 0.5x).
# Every key not named here has its dataclass default, as configs/vqbet.yaml spells out; the rvq keys below the
# ablated one repeat configs/vqbet.yaml's own choices (tests check that this file differs from configs/vqbet.yaml
# in the ablated key only):
# `drivebet train --config configs/ablations/vqbet_primary5.yaml --data SAMPLES --out RUN`.
model: vqbet
heads:
  primary_weight: 5.0
  secondary_weight: 0.5
rvq:
  num_quantizers: 3
  residual: cv
  frame: lane
