# VQ-BeT ablation (issue 10): one residual layer instead of three (paper: two layers beat one by 20..50 %).
# Every key not named here has its dataclass default, as configs/vqbet.yaml spells out; the rvq keys below the
# ablated one repeat configs/vqbet.yaml's own choices (tests check that this file differs from configs/vqbet.yaml
# in the ablated key only):
# `drivebet train --config configs/ablations/vqbet_one_layer.yaml --data SAMPLES --out RUN`.
model: vqbet
rvq:
  num_quantizers: 1
  residual: cv
  frame: lane
