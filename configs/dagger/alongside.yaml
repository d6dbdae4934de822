# A DAgger-only scenario (not in the hard suite, which lists configs/scenarios/): a leader 25-45 m ahead, 4-8 m/s
# slower, and a car beside the ego (centre 8 m behind to 8 m ahead, the ego's speed +- 1 m/s) that stays in its lane:
# the lane change the leader asks for is blocked until the car has gone by (the probes' lane_change_blocked, on the
# road). Driven with drawn route commands the planner is told towards the blocked lane (or the free one) and the
# labelling expert, wishing that side, waits behind the leader until the car is clear (docs/data.md#dagger-rounds):
#   drivebet data dagger --planner vq+route=RUN --scenario configs/dagger/alongside.yaml --set route.draw_rate=1.0 \
#     --label-every-s 0.5 --anticipate-s 1.5 --episodes 20 --seed 21000 --out DIR
description: DAgger-only - a slow leader ahead of the ego and a car alongside in the lane beside that stays, 12 s
env_id: highway-fast-v0
env: {}
duration_s: 12.0
alongside:
  offset_m: [-8.0, 8.0]
  speed_delta_mps: [-1.0, 1.0]
  leader_gap_m: [25.0, 45.0]
  leader_slower_mps: [4.0, 8.0]
