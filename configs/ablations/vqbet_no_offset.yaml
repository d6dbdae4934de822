# VQ-BeT ablation (issue 10): no offset head: the decoded codes are the plan (paper: -10..15 % fidelity).
# Every key not named here has its dataclass default, as configs/vqbet.yaml spells out; the rvq keys below the
# ablated one repeat configs/vqbet.yaml's own choices (tests check that this file differs from configs/vqbet.yaml
# in the ablated key only):
# `drivebet train --config configs/ablations/vqbet_no_offset.yaml --data SAMPLES --out RUN`.
model: vqbet
heads:
  offset: false
rvq:
  num_quantizers: 3
  residual: cv
  frame: lane
