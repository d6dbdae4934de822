description: a car beside the ego cuts into its gap at a time gap of 0.5-1.2 s, lateral time 0.6-3 s, 75-95 % of its speed
env_id: highway-fast-v0
env: {}
duration_s: 20.0
cut_in:
  start_s: [2.0, 4.0]          # s after the start when it may cut in (once at its gap)
  time_gap_s: [0.5, 1.2]       # its rear bumper this many seconds of the ego's speed ahead of the ego's front
  lateral_time_s: [0.6, 3.0]   # time constant of its lateral move (highway-env's 1 / KP_LATERAL)
  speed_ratio: [0.75, 0.95]    # its speed from then on, as a fraction of the ego's
