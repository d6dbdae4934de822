# Tiny record-highway config for tests and CI: highway-fast-v0 with few vehicles, 12 s episodes.
env_id: highway-fast-v0
env_config:
  lanes_count: 3
  vehicles_count: 8
duration_s: 12.0
min_candidate_s: 8.0
expert:
  discretionary_rate: [0.2, 0.3]   # more changes per second so that a few short episodes hold both directions
