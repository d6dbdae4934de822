description: the ego's lane (the right one of three) ends 150-300 m ahead at a block (3 -> 2 lanes, highway-fast-v0 traffic, none starting in the ending lane); fires in the last 30 m before the end
env_id: drivebet-lane-drop-v0
env:
  drop_distance: [150.0, 300.0]
  clear_before_end: 1000.0
duration_s: 25.0
lane_drop:
  zone_m: 30.0
