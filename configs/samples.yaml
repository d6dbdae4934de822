# drivebet data build: scene logs -> samples (see data_tools/build/config.py for every key).
observation:
  dt: 0.1                  # scene-log step, s
  history_s: 2.0           # ego history: 4 poses at t = -2.0, -1.5, -1.0, -0.5 s
  history_hz: 2.0
  future_s: 6.0            # target: 12 waypoints at t = 0.5 .. 6.0 s
  future_hz: 2.0
  max_objects: 16          # K nearest perceived objects
  perception_range: 100.0  # m
  occlusion: false         # true: hide objects whose centre ray crosses a nearer vehicle's box
  occlusion_candidates: 32
  kinematics_window_s: 0.5
  lanes_ahead: true        # lanes_ahead (B, 3, P, 2): ego / left / right lane centre points ahead, ego frame
  lanes_ahead_step: 10.0   # m of arc length between points: 10, 20, ..., 200 m ahead (6 s at 33 m/s)
  lanes_ahead_points: 20
  neighbours: true         # neighbours (B, 6, 2): gap, closing speed of the nearest observed car ahead / behind per lane
  neighbour_lateral: false # true: neighbours (B, 6, 4) with each car's offset from the ego lane centre and speed across it
  neighbour_lookahead_s: 1.5  # s: a car whose offset, moved on this long at its speed across the lane, lies in the ego
                              # lane takes an ego-lane slot (a cut-in fills "ego_ahead" before it crosses; the same
                              # 1.5 s as the demo recordings' anticipate_s); 0: by its offset now
  lane_ends: false         # true: ego_state (B, 14): + lane_end_ego / _left / _right, m along the road to where the
                           # ego's lane and the lanes beside it end (acceleration lanes, lane drops; a lane that goes
                           # on in its successor does not end), lane_ends_range where none ends that near, 0 where no
                           # lane lies beside (drivebet/lane_ends.py); off: the samples of before, byte for byte
  lane_ends_range: 200.0   # m, as far as lanes_ahead looks
anchor_interval_s: 0.5
min_future_s: 6.0          # keep only anchors with the full 6 s future
min_history_s: 0.0         # a partial (masked) history is allowed
max_gt_agents: 32
gt_range: 150.0
max_anchors_per_ego: 0       # 0 = all
max_anchors_per_scene: 4000   # seeded random subset: a 120 s SUMO scene has ~50k anchors, highway-v0 ~3k
exclude_crash: true
refused_wish_commands: false  # true: an anchor whose ego refuses a lane-change wish (scene log column refused_wish) at
                              # the anchor or up to refused_wish_window_s after it and keeps its lane takes that side's
                              # command, target the keep future (configs/samples-commands.yaml); false: hindsight only
refused_wish_window_s: 1.0    # s
splits: {train: 0.8, val: 0.1, test: 0.1}   # by scene; data build --split NAME: every scene into NAME (train: 0 allowed)
seed: 0
batch_size: 1024
