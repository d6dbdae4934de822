# `drivebet demo --out DIR`: the whole pipeline on a small default dataset, <= 30 min on 2 cores.
# Config files named here are looked up next to this file first, then in configs/.
seed: 0
highway:
  config: highway-fast.yaml # highway-fast-v0 traffic (3 lanes, 20 vehicles, 30 s), as driven closed-loop
  count: 240                # episodes (noise bursts drop ~23 % of anchors; 80 gave too few car-following states)
  workers: 2
  overrides: ["anticipate_s=1.5"]   # every recorded driver brakes for a car predicted in its lane within 1.5 s (a
                            # cut-in before it crosses): what the observation shows; highway-env's own rule (a car
                            # counts 1 m past the lane's edge) left the cut_in probe at 33 % (README "Demo results")
highway_fast:               # faster traffic: other vehicles and the expert at 25-30 m/s, the ego speeds the probes
  config: highway-fast.yaml #   ask about and highway-fast-v0's own traffic never reaches (its own run seed).
  count: 120                # 120 episodes: 28-30 m/s samples 0 -> 5,965; VQ-BeT probes lateral_offset 14 -> 53 %,
                            # heading_error 59 -> 69 %, closed loop still at every target (README "Demo results").
                            # With highway-fast.yaml hold_fraction 0.3 (60 episodes) or 0.15 (120) as well, greedy
                            # VQ-BeT or its DAgger round drifted off the road in 6 resp. 5 of 100 episodes
  workers: 2
  seed: 4000
  overrides: ["traffic_speed=[25.0, 30.0]", "expert.desired_speed=[25.0, 30.0]", "anticipate_s=1.5"]
highway_events:             # scripted close cut-ins and sudden slowdowns (data_tools/highway/cut_ins.py CutInEvents) in
  config: highway-fast.yaml #   the same fast traffic: the followers' hard braking that no other recording shows (the
  count: 120                #   probes' closing-leader and cut-in cases). Training data only: data build keeps these
  workers: 2                #   scenes out of val/test, so the open-loop test split is the natural driving it was
  seed: 5000
  overrides: ["traffic_speed=[25.0, 30.0]", "expert.desired_speed=[25.0, 30.0]", "cut_in.fraction=0.3",
              "cut_in.forced_per_min=30", "cut_in.brake_per_min=20", "anticipate_s=1.5",
              "cut_in.forced_lateral_tau_s=[0.6, 3.0]"]   # slow cut-ins too: ~1 m/s across, as the cut_in probe's
sumo:
  config: sumo.yaml
  count: 6                  # scenes
  workers: 2
samples: samples.yaml
# Training: one run after the other, each on 2 threads with the C kernels (drivebet/model/kernels, compiled with
# the machine's cc; without one the torch ops run). On a 2-core AMD EPYC without AVX-512/bf16 a VQ-BeT stage-2
# step took 245 ms at 1 thread, 96 ms at 2 threads with the kernels (`drivebet bench model --kernels`,
# 2026-12-23); the two runs side by side at 1 thread each took 1,262 s, the demo's largest stage.
vqbet:
  config: vqbet.yaml
  overrides: [train.threads=2]
  kernels: "1"              # DRIVEBET_KERNELS of this training only ("0": torch ops, the configs' default)
mlp:
  config: mlp.yaml
  overrides: [train.threads=2]
  kernels: "1"
side_by_side: false         # true: the MLP trains in a second process while VQ-BeT trains (then train.threads=1)
dagger:                     # a DAgger round: the trained VQ-BeT drives, the expert labels what it would do
  episodes: 0               # highway-fast-v0 episodes driven; 0: no DAgger round (the demo's round left greedy
                            # VQ-BeT's closed-loop score at 0.87 -> 0.87, issue 27; 20 episodes add ~6 min)
  seed: 2000                # traffic neither the recordings nor the closed-loop evaluation use
  label_every_s: 1.0
  anticipate_s: 1.5         # the labelling branches anticipate cut-ins as the recordings' teacher did (anticipate_s)
  workers: 2
  repeat: 20                # each DAgger sample drawn 20x per epoch (train.repeat): ~600 labels among 170k samples
  label_overrides: ["expert.discretionary_rate=[0.0, 0.0]"]   # the labelling expert makes no random lane-change
                            # wishes: a label changes lanes only for a reason the observation shows (MOBIL gain)
  overrides: [train.steps=1500, train.lr=0.0002]   # warm start (train.init) from the first VQ-BeT
open_loop:
  config: eval.yaml
  samples: 6                # K sampled plans per test sample
probes:
  config: probes.yaml          # behaviour probes on the trained VQ-BeT and MLP
closed_loop:
  config: closed_loop.yaml
  env: highway-fast-v0
  seed: 1000                # closed-loop episodes start from traffic the recordings never saw
  episodes: 10              # stock highway-fast-v0 traffic no longer separates planners: the suite slice does
  select: 8                 # VQ-BeT with sample-and-select over 8 plans
  workers: 2
  video: true
  overrides: []
scenarios:                  # a slice of the hard scenario suite (eval scenarios): scripted hazards in highway-env
  suite: hard               #   traffic, the learned planners beside expert, expert-tracked and cv
  scenarios: [cut-in, hard-brake, stopped-car]
  episodes: 8
  seed: 7000                # neither the recordings' nor the closed loop's seeds
  workers: 2
replay:                     # log replay (eval replay) of the recorded test scenes: the ego starts at the logged
  episodes: 20              #   driver's state, the other agents follow their logged paths with IDM; 20 of the
                            #   test scenes' (scene, ego, anchor) episodes spread evenly over them (40: 312 s
                            #   of the demo's wall time on 2 cores)
  mode: reactive
  horizon_s: 15.0
  workers: 2
