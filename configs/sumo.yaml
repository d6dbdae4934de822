# drivebet data record-sumo: generated highways recorded with libsumo at 10 Hz.
# A pair [lo, hi] is a range drawn uniformly per scene (per vType for traffic.car/truck);
# give lo == hi for a fixed value. curved/on_ramp/off_ramp are per-scene probabilities.
scenes: 8
network:
  lanes: [2, 5]                 # main-road lanes
  length: [1500.0, 2500.0]      # m
  lane_width: [3.3, 3.75]       # m
  speed_limit: [27.8, 36.1]     # m/s (100..130 km/h)
  curved: 0.6
  curvature: [0.0004, 0.0015]   # 1/m, peak curvature; kappa(s) = k sin(2 pi s / bend_length)
  bend_length: [600.0, 1200.0]  # m
  on_ramp: 0.5
  off_ramp: 0.5
  on_ramp_at: 0.3               # fraction of the length
  off_ramp_at: 0.8
  ramp_length: 200.0            # m
  ramp_offset: 25.0             # m, lateral distance of the ramp's far end
  ramp_speed: 22.0              # m/s
  accel_length: 250.0           # m
  decel_length: 200.0           # m
traffic:
  density: [8.0, 24.0]          # veh/km/lane (flow = density x free speed, capped at capacity)
  flow_per_lane: null           # veh/h/lane, replaces density when set
  capacity_per_lane: 1900.0     # veh/h/lane
  ramp_flow: [200.0, 700.0]     # veh/h
  exit_share: [0.05, 0.2]
  truck_share: [0.05, 0.2]
  car_types: 12
  truck_types: 4
  car_following: {Krauss: 0.4, IDM: 0.3, EIDM: 0.3}
  car:
    vclass: passenger
    length: [4.2, 5.1]
    width: [1.7, 2.0]
    max_speed: [45.0, 55.0]
    accel: [2.0, 3.5]
    decel: [4.0, 5.0]
    tau: [0.9, 1.6]
    sigma: [0.1, 0.5]
    min_gap: [1.5, 3.0]
    speed_factor: [0.9, 1.2]
    speed_dev: 0.08
    lc_strategic: [1.0, 3.0]
    lc_cooperative: [0.3, 1.0]
    lc_speed_gain: [0.5, 3.0]
    lc_keep_right: [0.3, 2.0]
    lc_assertive: [1.0, 2.0]
    lc_impatience: [0.0, 0.5]
  truck:
    vclass: truck
    length: [10.0, 18.0]
    width: [2.4, 2.6]
    max_speed: [22.2, 25.0]
    accel: [0.8, 1.4]
    decel: [3.0, 4.0]
    tau: [1.2, 2.0]
    sigma: [0.1, 0.4]
    min_gap: [2.5, 3.5]
    speed_factor: [0.95, 1.05]
    speed_dev: 0.03
    lc_strategic: [1.0, 3.0]
    lc_cooperative: [0.3, 1.0]
    lc_speed_gain: [0.2, 1.0]
    lc_keep_right: [1.0, 3.0]
    lc_assertive: [1.0, 2.0]
    lc_impatience: [0.0, 0.5]
recording:
  dt: 0.1                       # s
  warmup_s: 30.0                # s simulated before recording
  duration_s: 120.0             # s recorded
  min_track_s: 8.0              # s recorded to be an ego candidate (history 2 s + future 6 s)
  lanechange_duration: 3.5      # s, continuous lane changes (no lane-width jumps)
  time_to_teleport: 120.0       # s
  initial_fill: true            # start with the road populated at the scene density
