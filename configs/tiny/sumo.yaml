# Tiny SUMO scenes for tests and CI: a short road, a short warm-up and 40 s recorded.
scenes: 1
network:
  lanes: [3, 3]
  length: [900.0, 900.0]
  curved: 1.0
  curvature: [0.001, 0.001]
  bend_length: [800.0, 800.0]
  on_ramp: 1.0
  off_ramp: 1.0
  ramp_length: 150.0
  accel_length: 150.0
  decel_length: 120.0
traffic:
  density: [16.0, 16.0]
  ramp_flow: [500.0, 500.0]
  car_types: 6
  truck_types: 2
recording:
  warmup_s: 10.0
  duration_s: 40.0
  min_track_s: 8.0
