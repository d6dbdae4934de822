# drivebet data record-highway --config configs/highway-diverse.yaml: traffic that covers the roads and hazards
# of the scenario suite (eval scenarios --suite hard), not its seeds: per episode 2-5 lanes, density 0.5-2.5,
# 15-50 vehicles, traffic at 15-35 m/s, cut-ins that close in on a follower and sudden slowdowns, every driver
# anticipating a car moving into its lane 1.5 s ahead (as the demo's recordings). Record it on seeds the suite
# does not use (the suite: 6000 development, 7000-9000 report), e.g. --seed 10000.
env_id: highway-fast-v0
env_config: {}
env_ranges:
  lanes_count: [2, 5]
  vehicles_density: [0.5, 2.5]
  vehicles_count: [15, 50]
duration_s: 30.0
min_candidate_s: 8.0
expert:
  desired_speed: [18.0, 30.0]       # m/s (clipped to the 30 m/s speed limit)
  politeness: [0.0, 0.5]
  time_headway: [1.0, 2.0]
  discretionary_rate: [0.05, 0.15]
noise:
  rate_per_min: 3.0                 # recovery data, as configs/highway-fast.yaml
  hold_fraction: 0.0
traffic_speed: [15.0, 35.0]
cut_in:
  fraction: 0.2
  forced_per_min: 10.0
  brake_per_min: 10.0
  forced_lateral_tau_s: [0.6, 3.0]
anticipate_s: 1.5
