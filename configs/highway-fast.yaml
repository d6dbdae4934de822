# drivebet data record-highway --config configs/highway-fast.yaml: the traffic that
# `drivebet eval closed-loop --env highway-fast-v0` drives in (3 lanes, 20 IDM/MOBIL vehicles,
# density 1, 30 s episodes), recorded at 10 Hz with the expert ego. The demo trains on it.
env_id: highway-fast-v0
env_config: {}         # highway-fast-v0's own defaults, as in the closed loop
duration_s: 30.0       # s simulated per episode (the env's "duration")
min_candidate_s: 8.0   # s a vehicle must be present to serve as ego (2 s history + 6 s future)
expert:                # per-episode parameters drawn uniformly from [low, high]
  desired_speed: [22.0, 30.0]       # m/s (clipped to the 30 m/s speed limit)
  politeness: [0.0, 0.5]            # MOBIL p
  time_headway: [1.0, 2.0]          # s, IDM T
  discretionary_rate: [0.05, 0.15]  # 1/s, rate of wishing a change to a random adjacent lane
  wish_patience_s: 3.0              # s a wish waits for a safe gap
  min_acc_gain: 0.2                 # m/s^2, MOBIL threshold
  keep_right_bias: 0.1              # m/s^2
  safe_braking: 2.0                 # m/s^2, the most braking any change may impose
  min_gap: 2.0                      # m bumper-to-bumper
  min_interval_s: 3.0               # s between lane changes
  min_speed: 5.0                    # m/s
noise:                 # DART-style perturbation bursts (recovery data); targets never include a perturbed frame
  rate_per_min: 3.0             # bursts per minute per vehicle (Poisson); 0 = off
  duration_s: [0.3, 1.0]        # s, uniform burst length
  steer: [0.025, 0.10]          # rad, |steering offset| held over a burst (random sign): 0.2-0.7 m, 0.02-0.06 rad off
  accel: [0.5, 1.5]             # m/s^2, |acceleration offset| held over a burst (random sign)
  min_interval_s: 8.0           # s from a burst's end to that vehicle's next one
  vehicles: all                 # every vehicle (all are ego candidates); "ego" perturbs only the expert
  hold_fraction: 0.0            # share of bursts that are lateral holds: 2.5-4 s parallel to the lane, 0.2-0.6 m off
                                # (beside the demo's fast traffic, 0.3: greedy VQ-BeT off the road in 6 of 100 closed-
                                # loop episodes; 0.15: its DAgger round in 5 of 100 at density 1.5; README "Demo results")
  hold_offset_m: [0.2, 0.6]     # m beside the lane centre, random side
  hold_duration_s: [2.5, 4.0]   # s
cut_in:                # traffic that cuts in close (what the cut_in probes ask about; highway-env's MOBIL never imposes
                       # more than 2 m/s^2 on the new follower, so no recorded follower ever brakes hard for one)
  fraction: 0.0                 # share of the other vehicles, drawn per episode; never ego candidates; 0 = off
  max_braking_imposed: 6.0      # m/s^2 they may make their new follower brake (highway-env's ACC_MAX)
  min_acc_gain: 0.0             # m/s^2 MOBIL incentive threshold (highway-env 0.2)
  politeness: 0.0               # MOBIL p
  # scripted events by those vehicles (MOBIL, even at 6 m/s^2, almost never cuts in closer than ~30 m), per minute:
  forced_per_min: 0.0           # close cut-ins: a cutting-in car keeping its lane is sent across in front of a follower
  forced_gap_m: [8.0, 30.0]     #   m, bumper gap to that follower when it starts
  forced_slower_mps: [0.0, 6.0] #   its new target speed this far below the follower's
  brake_per_min: 0.0            # sudden slowdowns of a cutting-in car with a follower behind it
  brake_gap_m: [5.0, 40.0]      #   m, bumper gap to that follower
  brake_drop_mps: [4.0, 10.0]   #   drop of its target speed (its IDM then brakes at up to 6 m/s^2)
anticipate_s: 0.0     # s: every vehicle (expert and traffic) also counts a car as in its lane when the car's offset,
                      # moved on this long at its speed across the lane, lies in the lane: followers brake for a car
                      # moving in (a cut-in or a drift) before it crosses; 0: highway-env's rule (a car counts once its
                      # centre is less than 1 m outside the lane's edge)
env_ranges: {}        # per-episode draws of env config keys, uniform in [low, high] over env_config (lanes_count,
                      # vehicles_count as integers): configs/highway-diverse.yaml records every lane count and density
