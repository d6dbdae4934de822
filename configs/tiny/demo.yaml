# The demo smoke test: every stage on tiny configs, in well under 3 minutes.
seed: 0
highway:
  config: highway.yaml      # configs/tiny/highway.yaml
  count: 3
  workers: 1
highway_fast:               # faster traffic: other vehicles at 26-28 m/s
  config: highway.yaml
  count: 1
  workers: 1
  overrides: ["traffic_speed=[26.0, 28.0]"]
highway_events:             # scripted close cut-ins and slowdowns: train split only
  config: highway.yaml
  count: 1
  workers: 1
  seed: 5000
  overrides: ["cut_in.fraction=0.5", "cut_in.forced_per_min=60", "cut_in.brake_per_min=30"]
sumo:
  config: sumo.yaml
  count: 1
  workers: 1
samples: samples.yaml
vqbet:
  config: vqbet.yaml
  kernels: "1"              # the C kernels in VQ-BeT's trainings (and its DAgger round's), not the MLP's
mlp:
  config: mlp.yaml
side_by_side: true
dagger:
  episodes: 1
  seed: 2000
  repeat: 5
  workers: 1
  overrides: [train.steps=20]
open_loop:
  config: eval.yaml
  samples: 4
probes:
  config: probes.yaml          # configs/tiny/probes.yaml
closed_loop:
  config: closed_loop.yaml
  env: highway-fast-v0
  seed: 1000
  episodes: 2
  select: 4
  workers: 1
  video: true
scenarios:
  suite: hard
  scenarios: [hard-brake]
  episodes: 1
  seed: 7000
  workers: 1
replay:
  episodes: 1
  mode: reactive
  horizon_s: 5.0
  workers: 1
