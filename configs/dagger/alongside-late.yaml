# A DAgger-only scenario: configs/dagger/alongside.yaml's slow leader and car alongside, placed 2-3 s into the
# episode (alongside.start_s) relative to the ego then, so that DAgger, which labels only once the observation's
# 2 s history lies behind the ego, labels the states the probes' lane_change_blocked asks about: closing in on the
# leader with the car beside overlapping (placed at the start, a planner has braked and the car pulled away by
# then: 3 of 2,300 round-5 labels had a closing leader). 8 s: the labels after the car has cleared add little.
#   drivebet data dagger --planner vq+route=RUN --scenario configs/dagger/alongside-late.yaml --set route.draw_rate=1.0 \
#     --label-every-s 0.5 --anticipate-s 1.5 --episodes 60 --seed 21500 --out DIR
description: DAgger-only - a slow leader ahead of the ego and a car alongside in the lane beside, placed 2-3 s in, 8 s
env_id: highway-fast-v0
env: {}
duration_s: 8.0
alongside:
  offset_m: [-8.0, 8.0]
  speed_delta_mps: [-1.0, 1.0]
  leader_gap_m: [25.0, 45.0]
  leader_slower_mps: [4.0, 8.0]
  start_s: [2.0, 3.0]
