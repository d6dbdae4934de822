# Tiny build config for tests and CI: same features as configs/samples.yaml, fewer anchors.
observation:
  dt: 0.1
  history_s: 2.0
  history_hz: 2.0
  future_s: 6.0
  future_hz: 2.0
  max_objects: 16
  perception_range: 100.0
  occlusion: false
  occlusion_candidates: 32
  kinematics_window_s: 0.5
  lanes_ahead: true
  lanes_ahead_step: 10.0
  lanes_ahead_points: 20
  neighbours: true
  neighbour_lookahead_s: 0.0   # tiny samples: ego-lane slots by the offset now (the default anticipates 1.5 s)
anchor_interval_s: 0.5
min_future_s: 6.0
min_history_s: 0.0
max_gt_agents: 32
gt_range: 150.0
max_anchors_per_ego: 200
max_anchors_per_scene: 2000
exclude_crash: true
splits: {train: 0.6, val: 0.2, test: 0.2}   # by scene; data build --split NAME: every scene into NAME (train: 0 allowed)
seed: 0
batch_size: 1024
