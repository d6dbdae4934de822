description: highway-fast-v0 with every other car at 25-35 m/s
env_id: highway-fast-v0
env: {}
traffic_speed:
  speed_mps: [25.0, 35.0]
