# drivebet eval probes: scripted situations on a straight 3-lane highway (highway-fast-v0's road:
# lanes 4 m wide, lane 0 leftmost), built through drivebet.observation.build_observation.
seed: 0                  # sampling seed (one stream per probe family)
num_samples: 8           # K sampled plans per case, besides the greedy one
temperature: 1.0
top_k: null
substeps: 5              # collision checks per 0.5 s waypoint interval (plans and futures interpolated)
margin_length_m: 1.0     # added to the ego box length for the overlap test (0.5 m at each end)
margin_width_m: 0.2      # added to the ego box width (0.1 m at each side)
max_in_lane_decel_mps2: 6.0   # leader_closing / stopped_car cases needing more constant braking than this are
                         # left out: their command is keep (no lane change), and the expert's IDM brakes at most
                         # 6 m/s^2 (highway-env's ACC_MAX), so no training sample shows it; its probe row failed
                         # exactly those 9 stopped_car cases (25 m/s at 50 m: 6.3, 30 m/s at 70 m: 6.5, at 50 m:
                         # 9.1 m/s^2 - the last beyond any car's tyre grip without a reaction time). null = keep all
lanes: 3
lane_width: 4.0          # m
road_length: 10000.0     # m
ego_x: 1000.0            # m, world x of the ego at the anchor
vehicle_length: 5.0      # m, ego and scripted cars (highway-env's car)
vehicle_width: 2.0
speeds: [20.0, 25.0, 30.0]   # m/s, ego speed of every family's variants
plot_cases: 4            # cases drawn per family plot (evenly spread over the family's cases)
lateral_offset:          # constant offset for the whole 2 s history, heading along the lane
  offsets_m: [-0.5, -0.2, 0.2, 0.5]
  tolerance_m: 0.3       # pass: |offset| at 6 s <= min(tolerance, fraction x initial offset), no lane change
  fraction: 0.5
heading_error:           # at the lane centre now, driven straight at that heading for 2 s
  headings_rad: [-0.05, -0.02, 0.02, 0.05]
  tolerance_m: 0.3       # pass: |offset| at 6 s <= tolerance, no lane change
leader_closing:          # leader in the ego lane, bumper gap, slower by the closing speed
  closing_mps: [3.0, 6.0]
  gaps_m: [10.0, 20.0, 30.0]
stopped_car:             # a stopped car in the ego lane, bumper gap (its centre within the 100 m perception range:
  gaps_m: [50.0, 70.0, 90.0]   # a case whose car is beyond the run's range is left out - no planner could see it)
cut_in:                  # a car ahead in the adjacent lane, already moving into the ego lane
  gaps_m: [10.0, 20.0, 30.0]
  slower_mps: 4.0
  lateral_speed_mps: 1.0
  start_offset_m: 1.0    # already this far from its lane centre towards the ego lane
lane_change:             # a slow leader in the ego lane; the adjacent lane free, or a car alongside in it
  gap_m: 30.0
  slower_mps: 6.0
  alongside_m: [-6.0, 0.0, 6.0]   # blocked: the alongside car's centre ahead of the ego's, m
command_following:       # told keep / left / right (planners without a command input: n/a; cv and expert judged)
  leader: [false, true]  # keep and free cases without / with lane_change's slow leader ahead (gap_m, slower_mps)
  alongside_m: [-6.0, 0.0, 6.0]   # blocked: a car alongside in the asked lane at the ego's speed, centre ahead, m
expert:                  # the IDM/MOBIL expert reference row (eval/probe_expert.py; --no-expert leaves it out)
  lane_policy: command   # command: 0 keep = no lane change, 1/2 = change to that side once MOBIL's safety holds;
                         # mobil: the command ignored, MOBIL decides (incentive, keep-right bias, safety)
  time_headway_s: 1.5    # IDM T, the middle of the recorder's [1.0, 2.0] s (desired speed = the ego's speed now)
  politeness: 0.25       # MOBIL p, the middle of the recorder's [0.0, 0.5]
