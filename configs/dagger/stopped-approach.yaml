# A DAgger-only scenario (not in the hard suite, which lists configs/scenarios/): stopped-car's broken-down car
# nearer (110-170 m: first seen 1-3 s in) in traffic at 20-32 m/s (the ego too), 10 s - the approach and the stop,
# not the standing. Driven told keep with a keep-lane labeller it gives the states of a planner meeting a stopped car
# in its lane, each answered by braking (docs/data.md#dagger-rounds):
#   drivebet data dagger --planner vq+route=RUN --scenario configs/dagger/stopped-approach.yaml --keep-lane \
#     --set route.otherwise=keep --label-every-s 0.5 --anticipate-s 1.5 --episodes 36 --seed 18080 --out DIR
description: DAgger-only variant of stopped-car - a broken-down car 110-170 m ahead in the ego's lane, traffic and ego at 20-32 m/s, 10 s (the approach and the stop, not the standing)
env_id: highway-fast-v0
env: {}
duration_s: 10.0
traffic_speed:
  speed_mps: [20.0, 32.0]
stopped_car:
  ahead_m: [110.0, 170.0]
