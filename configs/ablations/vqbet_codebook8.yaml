# VQ-BeT ablation (issue 10): codebook of 8 codes per layer instead of 16.
# Every key not named here has its dataclass default, as configs/vqbet.yaml spells out; the rvq keys below the
# ablated one repeat configs/vqbet.yaml's own choices (tests check that this file differs from configs/vqbet.yaml
# in the ablated key only):
# `drivebet train --config configs/ablations/vqbet_codebook8.yaml --data SAMPLES --out RUN`.
model: vqbet
rvq:
  codebook_size: 8
  num_quantizers: 3
  residual: cv
  frame: lane
