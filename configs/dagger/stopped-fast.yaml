# A DAgger-only scenario: configs/dagger/stopped-approach.yaml with faster traffic (28-34 m/s), issue 27's round 4
# (docs/results/2026-12-24-standing-and-drawn-commands.md: session 19 drove it from a scratch copy of this file).
# Driven told keep with a keep-lane labeller it gives the fast approach to a stopped car, answered by braking:
#   drivebet data dagger --planner vq+route=RUN --scenario dagger/stopped-fast.yaml --keep-lane \
#     --set route.otherwise=keep --label-every-s 0.5 --anticipate-s 1.5 --episodes 24 --seed 19050 --out DIR
description: DAgger-only variant of stopped-car - a broken-down car 110-170 m ahead in the ego's lane, traffic and ego at 28-34 m/s, 10 s (the fast approach and the stop)
env_id: highway-fast-v0
env: {}
duration_s: 10.0
traffic_speed:
  speed_mps: [28.0, 34.0]
stopped_car:
  ahead_m: [110.0, 170.0]
