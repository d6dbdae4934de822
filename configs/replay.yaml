# Log-replay closed loop (drivebet eval replay): which episodes a scene log gives, how its agents react.
# The tracker, metrics and planner settings come from configs/closed_loop.yaml (--config).
horizon_s: 15.0           # s driven from each anchor (--horizon-s; less where the log ends sooner)
history_s: 2.0            # s of logged ego track before an anchor (raised to a planner's observation history)
anchor_stride_s: 15.0     # s between two anchors of one ego
min_duration_s: 5.0       # s of logged ego track an anchor needs after it
egos: recorded            # recorded: the recorder's ego (every ego candidate where a scene has none); candidates: all
idm:                      # reactive agents (--mode reactive): IDM along their logged paths
  model: idm+             # idm+ (keeps the desired speed behind a leader beyond the desired gap) or idm
  max_accel: 1.5          # m/s^2
  comfort_decel: 3.0      # m/s^2
  max_decel: 8.0          # m/s^2, the hardest braking
  headway_s: 1.0          # s (SUMO drivers keep ~1 s; with 1.5 s agents fall back behind their logged gaps)
  min_gap: 2.0            # m, bumper to bumper when standing
  delta: 4.0
  min_desired_speed: 1.0  # m/s, floor of the desired speed (the logged speed at the agent's point of its path)
  lookahead_m: 120.0      # m of path searched for a leader
  step_m: 2.0             # m between the path points searched
  yield_lane_changes: false  # true: MOBIL check before a logged lane change, yield while the target lane's gap is
                            # unsafe; off: on the demo's SUMO test scenes it added crashes (the logged driver 3 -> 5
                            # of 40 episodes, the MLP 2 -> 6, VQ-BeT 15 -> 16, cv 3 -> 4) (2026-12-23)
  safe_decel: 4.0         # m/s^2, MOBIL's b_safe: the hardest braking entering may force on the new follower or the agent
video:                    # --video's top-down view (frame rate and stride: the closed-loop config's video.fps / every)
  width: 800              # px
  height: 320             # px
  scale: 5.0              # px per m: 160 m x 64 m
  ego_at: 0.3             # the ego's column as a fraction of the width (48 m behind, 112 m ahead)
  hold_s: 1.5             # s the last frame (the crash) stays before the GIF loops
