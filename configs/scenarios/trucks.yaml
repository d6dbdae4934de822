description: 10-15 % of the vehicles are 12 m trucks at 16-20 m/s keeping the two right lanes
env_id: highway-fast-v0
env: {}
trucks:
  fraction: [0.10, 0.15]
  speed_mps: [16.0, 20.0]
  right_lanes: 2
