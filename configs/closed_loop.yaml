# Closed-loop evaluation (drivebet eval closed-loop / bench closed-loop). Figures: METRICS.md "Closed loop".
# The simulation runs at 10 Hz (data_tools.highway.env.SIM_HZ, the rate the data was recorded at).
replan_hz: 2                # planner calls per second (divides 10)
duration_s: null            # s per episode; null: the env's own "duration" (highway-fast-v0 30 s, highway-v0 40 s)
default_duration_s: 40.0    # s, for envs without a "duration" (merge-v0 also ends past the ramp)
torch_threads: 1            # per process, so figures do not depend on --workers
steady_past: false          # ego history before the episode (highway-env has none): masked; true: driven back steadily
env:                        # highway-env config overrides (unknown keys are rejected)
  common: {}                # for every env
  per_env: {}               # e.g. {highway-v0: {vehicles_count: 30}}
expert:                     # the IDM/MOBIL expert (--planner expert), as in configs/highway.yaml
  desired_speed: [22.0, 30.0]
  politeness: [0.0, 0.5]
  time_headway: [1.0, 2.0]
  discretionary_rate: [0.05, 0.15]
  wish_patience_s: 3.0
  min_acc_gain: 0.2
  keep_right_bias: 0.1
  safe_braking: 2.0
  min_gap: 2.0
  min_interval_s: 3.0
  min_speed: 5.0
tracker:                    # pure pursuit + P control on speed, inside the plan-tracking ego
  lookahead_min: 6.0        # m
  lookahead_time: 0.45      # s: lookahead = max(lookahead_min, lookahead_time * speed)
  speed_gain: 2.0           # 1/s
  speed_preview: 0.5        # s ahead on the plan's speed profile (1/speed_gain: ramps followed without lag)
  max_accel: 2.2            # m/s^2 (under nuPlan's comfort bound of 2.40)
  max_decel: 6.0            # m/s^2
  max_steering: 0.5         # rad
  max_jerk: 4.0             # m/s^3: the acceleration command changes at most this fast per step (0: unlimited)
  max_lat_accel: 0.0        # m/s^2: steered curvature at most max_lat_accel / v^2 (0: unlimited)
  emergency_decel: 4.05     # m/s^2: braking harder than this skips the jerk limit on its way down (0: always limited;
                            # nuPlan's comfort bound: such a plan has lost comfort anyway)
fallback:
  decel: 4.0                # m/s^2: a NaN/inf or empty plan is replaced by braking in lane at this rate
planner:                    # learned planners without +selectK
  greedy: true
  temperature: 1.0
  top_k: null
  hysteresis: 0.0           # log-odds bonus for the primary code chosen at the last replan (VQ-BeT; 0: off)
  ensemble: 0.0             # weight of the previous plan where it overlaps the new one (0: off; 0.5 helped a
                            # model without lane/neighbour features, hurt the current one: see README)
  execute_s: 0.0            # s of each plan executed before planning again (0: replan at every replan_hz tick)
  commit_s: 0.0             # s a lane change planned under free is held, the next replans told its side (0: off)
select:                     # NAME+selectK=RUN: K sampled plans, scored, the best executed
  temperature: 1.0
  top_k: null
  agent_range: 150.0        # m, agents rolled out (constant velocity, and following their lane)
  progress_tolerance: 0.5   # m: plans this close to the best progress tie; the most probable wins
  substeps: 5               # collision/off-road checks per waypoint interval (5: every 0.1 s)
  margin_length: 2.0        # m added to the ego's length in the collision check (1 m ahead, 1 m behind)
  margin_width: 0.4         # m added to the ego's width (0.2 m each side)
  headway_s: 1.0            # s: time gap kept to a car ahead along the plan (ego box stretched by speed x it)
  consistency_weight: 5.0   # m of progress worth 1 m of lateral deviation from the previous plan (anti-weaving)
  lane_change_cost: 10.0    # m of progress a plan ending one lane away gives up (a lane change must pay for itself)
  brake_decel: 4.0          # m/s^2: every sampled path is also scored driven braking at this rate (0: off)
route:                      # NAME+route=RUN: the navigation command handed to a command-conditioned run
  lane_end_m: 150.0         # m: left / right where the ego's lane ends this near and the lane on that side goes on
  horizon_s: null           # s of a replayed log's lane changes the route reads (null: the plan's horizon)
  beside_end: keep          # keep | free: the command where the ego's lane goes on and a lane beside it ends within
                            # lane_end_m (merge-v0's acceleration lane; a dropped lane just left)
  otherwise: free           # free | keep: the command where the route says nothing (keep: drive told keep)
  draw_rate: 0.0            # 1/s: where the route says nothing, draw a left / right command of its own at this Poisson rate
                            # (a side with a lane beside; 0: never) - data dagger's told-left / right states
  draw_hold_s: 6.0          # s a drawn command lasts at most; it ends once the ego is a lane to that side
metrics:
  min_lon_accel: -4.05      # m/s^2 (nuPlan comfort bounds)
  max_lon_accel: 2.40
  max_abs_lat_accel: 4.89
  max_abs_yaw_rate: 0.95    # rad/s
  max_abs_lon_jerk: 4.13    # m/s^3
  derivative_window: 15     # samples at 10 Hz (Savitzky-Golay, as nuPlan)
  derivative_order: 2
  comfort_edges: skip       # the first / last 0.7 s not judged (no centred window); fit: nuPlan's edge polynomial
  ttc_threshold: 0.95       # s
  min_progress_ratio: 0.2   # of the expert's progress on the same seed
  weight_progress: 5.0
  weight_ttc: 5.0
  weight_comfort: 2.0
  lane_change_hold_s: 1.0   # s a new lane must be held to count
video:
  episode: 0
  fps: 10
  every: 1                  # keep every n-th simulation step
  screen_width: 900
  screen_height: 200
