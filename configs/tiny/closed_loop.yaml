# Tiny closed-loop config for tests and CI: highway-fast-v0 with few vehicles, 8 s episodes.
replan_hz: 2
duration_s: 8.0
env:
  common:
    vehicles_count: 8
video:
  every: 2
  screen_width: 600
  screen_height: 150
