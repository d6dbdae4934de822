description: a broken-down car stands in the ego's lane 130-200 m ahead (beyond the 100 m perception range), the lane between them clear
env_id: highway-fast-v0
env: {}
duration_s: 20.0
stopped_car:
  ahead_m: [130.0, 200.0]
