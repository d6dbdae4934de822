# Open-loop evaluation (drivebet eval open-loop). Every figure is defined in METRICS.md.
batch_size: 1024            # samples per planner call
num_samples: 6              # K sampled plans per sample: minADE_K, minFDE_K, miss rate, diversity
temperature: 1.0            # sampling temperature of the code heads
top_k: null                 # sample among the top-k codes only (null: all)
seed: 0                     # sampled plans of the batch starting at sample i use seed + i
waypoint_dt: 0.5            # s between waypoints; must match the samples (observation.future_hz)
nuscenes_horizons_s: [1.0, 2.0, 3.0]   # the nuScenes table; Avg = their mean
extended_horizons_s: [4.0, 5.0, 6.0]   # our extension to 6 s; Avg6 = mean of all six
miss_threshold: 2.0         # m: minFDE_K above this is a miss
n_examples: 4               # BEV example panels per planner
command: label              # a command-conditioned run is told the samples' hindsight command (label) or free
grid:                       # both grid collision rules: ST-P3's (stp3) and centre-in-box (idealised)
  cell: 0.5                 # m
  x_range: [-60.0, 240.0]   # m, ego frame; covers 6 s at 40 m/s; stp3 clips waypoints beyond onto the border
  y_range: [-30.0, 30.0]    # m
  ego_length: 4.084         # m, the nuScenes ego
  ego_width: 1.85           # m
  offset: 0.5               # m, ego box centre ahead of the waypoint (stp3: of the origin, then moved)
  own_size: false           # true: use the ego's own length/width instead (then not ST-P3's footprint)
exact:                      # collision, exact mode (oriented boxes, separating axes)
  min_step: 1.0             # m: shorter waypoint steps keep the previous heading
