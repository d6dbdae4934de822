# A DAgger-only scenario: configs/dagger/alongside-late.yaml's slow leader and car alongside in slow traffic (ego and
# traffic at 6-15 m/s), the state of the lane_change_blocked collisions behind a stopped car (session 26, dev
# stopped-car episode 66: braking in the left lane, the ego changed into a car that had been alongside for seconds).
#   drivebet data dagger --planner vq+route=RUN --scenario configs/dagger/alongside-slow.yaml --set route.draw_rate=1.0 \
#     --label-every-s 0.5 --anticipate-s 1.5 --episodes 60 --seed 22000 --out DIR
description: DAgger-only - alongside-late in slow traffic (ego and traffic 6-15 m/s), placed 2-3 s in, 8 s
env_id: highway-fast-v0
env: {}
duration_s: 8.0
traffic_speed:
  speed_mps: [6.0, 15.0]
alongside:
  offset_m: [-8.0, 8.0]
  speed_delta_mps: [-1.0, 1.0]
  leader_gap_m: [12.0, 30.0]
  leader_slower_mps: [2.0, 5.0]
  start_s: [2.0, 3.0]
