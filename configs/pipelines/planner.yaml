# Issue 27's planner from a fresh clone: `drivebet pipeline configs/pipelines/planner.yaml --out planner`.
# Greedy command-conditioned VQ-BeT (+route) in three training seeds: the demo's recordings and the diverse ones
# (2-5 lanes, densities 0.5-2.5, lane drops, merges, 40 SUMO scenes), then five DAgger rounds in the hard suite's
# scenarios (the fifth a DAgger-only one), each driven by the previous round's runs and labelled by the recorded teacher's rule, then the report
# (probes, the suite, open loop on the demo's test scenes and on new-seed SUMO and highway scenes, log replay).
# Sessions 15-19 ran these commands by hand
# (docs/results/2026-12-24-*.md, every figure there); this file is that chain with the same seeds and options.
# Cost on a 2-core AMD EPYC without AVX-512 (2026-12-24, `--list` gives each stage's seconds once run):
# recordings and builds about 32 min, the MLP and the three base trainings about 45 min, each DAgger round 40-60
# min (driving 30-50, build 1-4, three fine-tunes 8; round 5 about 25), the report about 2 h at 100 suite episodes (the suite alone 110 min, 2026-12-25): 6-7 h in all.
# It resumes where it stopped; `--until TEXT` stops after a stage, `--var suite_episodes=30` sizes the report.
description: issue 27's VQ-BeT planner (diverse data, five DAgger rounds, three seeds) and its report
vars:
  suite_episodes: 100       # per scenario of `eval scenarios --suite hard`
  suite_seed: 9600          # the report seed: never used to choose anything (issue 27's notes)
  replay_episodes: 40
  report_round: r5          # the round whose runs and samples the report judges
  build: data build --config samples-commands.yaml --set observation.lane_ends=true --set keep_splits=${out}/samples/base --workers 2
  logs: ${out}/logs/highway ${out}/logs/highway_fast ${out}/logs/highway_events ${out}/logs/sumo ${out}/logs/diverse ${out}/logs/lanedrop ${out}/logs/merge ${out}/logs/sumo40
  vq: --config vqbet.yaml --set encoder.use_command=true --set train.threads=2
  finetune: --set train.steps=1500 --set train.lr=0.0002 --set train.repeat_refused=10 --set train.refused_keep=0.5
  dagger: --anticipate-s 1.5 --workers 2
lists:
  # per training seed S: round 1's seeds (14000 + 1000 S, scenario +100 each) and episode counts (seed 0 drove
  # more), rounds 2-5's seeds (17000 / 18000 / 19000 / 21500 + 100 S)
  seeds:
    - {S: 0, r1: 14000, ld: 60, dn: 30, mg: 30, hb: 40, ci: 40, r2: 17000, r3: 18000, r4: 19000, r5: 21500}
    - {S: 1, r1: 15000, ld: 40, dn: 20, mg: 20, hb: 30, ci: 30, r2: 17100, r3: 18100, r4: 19100, r5: 21600}
    - {S: 2, r1: 16000, ld: 40, dn: 20, mg: 20, hb: 30, ci: 30, r2: 17200, r3: 18200, r4: 19200, r5: 21700}
  seed0:                    # highway-v0's long episodes: seed 0 only (time)
    - {S: 0, r3: 18000, r4: 19000}
stages:
  # --- recordings: the demo's four (configs/demo.yaml's seeds and options: the same scenes) ---
  - name: record highway-env (demo)
    run: data record-highway --config highway-fast.yaml --episodes 240 --seed 0 --workers 2 --out ${out}/logs/highway --set anticipate_s=1.5
  - name: record highway-env (demo, fast traffic)
    run: data record-highway --config highway-fast.yaml --episodes 120 --seed 4000 --workers 2 --out ${out}/logs/highway_fast --set 'traffic_speed=[25.0, 30.0]' --set 'expert.desired_speed=[25.0, 30.0]' --set anticipate_s=1.5
  - name: record highway-env (demo, scripted cut-ins)
    run: >-
      data record-highway --config highway-fast.yaml --episodes 120 --seed 5000 --workers 2 --out ${out}/logs/highway_events
      --set 'traffic_speed=[25.0, 30.0]' --set 'expert.desired_speed=[25.0, 30.0]' --set cut_in.fraction=0.3
      --set cut_in.forced_per_min=30 --set cut_in.brake_per_min=20 --set anticipate_s=1.5 --set 'cut_in.forced_lateral_tau_s=[0.6, 3.0]'
  - name: record SUMO (demo)
    run: data record-sumo --config sumo.yaml --scenes 6 --seed 0 --workers 2 --out ${out}/logs/sumo
  # --- the diverse recordings (session 15; seeds 10000-13000) ---
  - name: record highway-env (diverse)
    run: data record-highway --config highway-diverse.yaml --episodes 240 --seed 10000 --out ${out}/logs/diverse --workers 2 --set 'cut_in.brake_drop_mps=[6.0, 25.0]'
  - name: record highway-env (lane drop)
    run: data record-highway --config highway-fast.yaml --set env_id=drivebet-lane-drop-v0 --set anticipate_s=1.5 --episodes 160 --seed 11000 --out ${out}/logs/lanedrop --workers 2
  - name: record highway-env (merge)
    run: data record-highway --config highway-fast.yaml --set env_id=merge-v0 --set anticipate_s=1.5 --episodes 120 --seed 12000 --out ${out}/logs/merge --workers 2
  - name: record SUMO (40 scenes)
    run: data record-sumo --scenes 40 --seed 13000 --out ${out}/logs/sumo40 --workers 2
  # --- samples: the demo's (its split, and the MLP reference), the diverse set, the demo's test scenes with commands
  - name: build samples (demo)
    run: data build --config samples.yaml --logs ${out}/logs/highway ${out}/logs/highway_fast ${out}/logs/highway_events ${out}/logs/sumo --out ${out}/samples/demo --workers 2
  - name: build samples (base)
    run: data build --config samples-commands.yaml --set observation.lane_ends=true --set keep_splits=${out}/samples/demo --logs ${logs} --out ${out}/samples/base --workers 2
  - name: build samples (demo test scenes, commands)
    run: data build --config samples-commands.yaml --set observation.lane_ends=true --logs ${out}/logs/highway ${out}/logs/highway_fast ${out}/logs/highway_events ${out}/logs/sumo --out ${out}/samples/demo_commands --workers 2
  - name: train MLP (the demo's reference)
    run: train --config mlp.yaml --data ${out}/samples/demo --out ${out}/runs/mlp --set train.threads=2
    env: {DRIVEBET_KERNELS: "1"}
  - name: train VQ-BeT (base, 3 seeds)
    run: train ${vq} --data ${out}/samples/base --out ${out}/runs/base --seeds 0 1 2
    env: {DRIVEBET_KERNELS: "1"}
  # --- DAgger round 1 (session 16): the base runs drive the suite's lane-drop, dense, merge, hard-brake, cut-in ---
  - name: "round 1: DAgger lane-drop, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/base/seed-${S} --scenario lane-drop --episodes ${ld} --seed ${r1} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free --out ${out}/dagger/r1/s${S}/lane-drop
  - name: "round 1: DAgger dense, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/base/seed-${S} --scenario dense --episodes ${dn} --seed ${r1+100} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free --out ${out}/dagger/r1/s${S}/dense
  - name: "round 1: DAgger merge, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/base/seed-${S} --scenario merge --episodes ${mg} --seed ${r1+200} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free --out ${out}/dagger/r1/s${S}/merge
  - name: "round 1: DAgger hard-brake, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/base/seed-${S} --scenario hard-brake --episodes ${hb} --seed ${r1+300} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free --out ${out}/dagger/r1/s${S}/hard-brake
  - name: "round 1: DAgger cut-in, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/base/seed-${S} --scenario cut-in --episodes ${ci} --seed ${r1+400} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free --out ${out}/dagger/r1/s${S}/cut-in
  - name: "round 1: build"
    run: ${build} --logs ${logs} glob:${out}/dagger/r[1]/*/* --out ${out}/samples/r1
  - name: "round 1: fine-tune (3 seeds)"
    run: >-
      train ${vq} --data ${out}/samples/r1 --out ${out}/runs/r1 --seeds 0 1 2 --init ${out}/runs/base --set 'train.repeat={dagger: 20}' --set train.steps=1500 --set train.lr=0.0002
    env: {DRIVEBET_KERNELS: "1"}
  # --- round 2 (session 17): keep-lane labels at a stopped car, dense and trucks; refused commands weighted ---
  - name: "round 2: DAgger stopped-car (keep-lane), seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r1/seed-${S} --scenario stopped-car --keep-lane --episodes 30 --seed ${r2} ${dagger} --out ${out}/dagger/r2/s${S}/stopped-keep
  - name: "round 2: DAgger dense, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r1/seed-${S} --scenario dense --episodes 15 --seed ${r2+10} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --out ${out}/dagger/r2/s${S}/dense
  - name: "round 2: DAgger trucks, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r1/seed-${S} --scenario trucks --episodes 15 --seed ${r2+20} ${dagger} --set 'expert.discretionary_rate=[0.0, 0.0]' --out ${out}/dagger/r2/s${S}/trucks
  - name: "round 2: build"
    run: ${build} --logs ${logs} glob:${out}/dagger/r[12]/*/* --out ${out}/samples/r2
  - name: "round 2: fine-tune (3 seeds)"
    run: >-
      train ${vq} --data ${out}/samples/r2 --out ${out}/runs/r2 --seeds 0 1 2 --init ${out}/runs/r1 --set 'train.repeat={dagger: 20}' ${finetune}
    env: {DRIVEBET_KERNELS: "1"}
  # --- round 3 (session 18): the approach to a stopped car told keep, hard braking, random wishes ---
  - name: "round 3: DAgger stopped-approach (keep-lane), seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r2/seed-${S} --scenario dagger/stopped-approach.yaml --episodes 45 --seed ${r3} ${dagger} --label-every-s 0.5 --keep-lane --out ${out}/dagger/r3/s${S}/stopped-approach
  - name: "round 3: DAgger hard-brake (keep-lane), seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r2/seed-${S} --scenario hard-brake --episodes 12 --seed ${r3+50} ${dagger} --label-every-s 0.5 --keep-lane --out ${out}/dagger/r3/s${S}/hard-brake
  - name: "round 3: DAgger stopped-approach told keep, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r2/seed-${S} --scenario dagger/stopped-approach.yaml --episodes 36 --seed ${r3+80} ${dagger} --label-every-s 0.5 --keep-lane --set route.otherwise=keep --out ${out}/dagger/r3/s${S}/stopped-told-keep
  - name: "round 3: DAgger dense with wishes, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r2/seed-${S} --scenario dense --episodes 15 --seed ${r3+60} ${dagger} --set 'expert.discretionary_rate=[0.5, 1.0]' --out ${out}/dagger/r3/s${S}/wish-dense
  - name: "round 3: DAgger highway-v0 with wishes, seed ${S}"
    each: seed0
    run: data dagger --planner vq+route=${out}/runs/r2/seed-${S} --scenario highway-v0 --episodes 8 --seed ${r3+70} ${dagger} --set 'expert.discretionary_rate=[0.5, 1.0]' --out ${out}/dagger/r3/s${S}/wish-highway-v0
  - name: "round 3: build"
    run: ${build} --logs ${logs} glob:${out}/dagger/r[123]/*/* --out ${out}/samples/r3
  - name: "round 3: fine-tune (3 seeds)"
    run: >-
      train ${vq} --data ${out}/samples/r3 --out ${out}/runs/r3 --seeds 0 1 2 --init ${out}/runs/r1 --set 'train.repeat={dagger: 20}' ${finetune}
    env: {DRIVEBET_KERNELS: "1"}
  # --- round 4 (session 19): a stopped car driven free (no label where the expert stands), its fast approach told
  # keep, drawn route commands; the DAgger pool drawn 10x (chosen on dev: closed-loop stopped-car, open loop); keep
  # samples with a car staying alongside told towards it (train.blocked_told 1, session 22; chosen on the dev probes) ---
  - name: "round 4: DAgger stopped-car, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r3/seed-${S} --scenario stopped-car --episodes 20 --seed ${r4} ${dagger} --label-every-s 0.5 --out ${out}/dagger/r4/s${S}/stopped-car-free
  - name: "round 4: DAgger stopped-fast told keep, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r3/seed-${S} --scenario dagger/stopped-fast.yaml --episodes 24 --seed ${r4+50} ${dagger} --label-every-s 0.5 --keep-lane --set route.otherwise=keep --out ${out}/dagger/r4/s${S}/stopped-fast-keep
  - name: "round 4: DAgger dense with drawn commands, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r3/seed-${S} --scenario dense --episodes 16 --seed ${r4+70} ${dagger} --label-every-s 0.5 --set route.draw_rate=0.15 --out ${out}/dagger/r4/s${S}/drawn-dense
  - name: "round 4: DAgger highway-v0 with drawn commands, seed ${S}"
    each: seed0
    run: data dagger --planner vq+route=${out}/runs/r3/seed-${S} --scenario highway-v0 --episodes 6 --seed ${r4+80} ${dagger} --label-every-s 0.5 --set route.draw_rate=0.15 --out ${out}/dagger/r4/s${S}/drawn-highway-v0
  - name: "round 4: build"
    run: ${build} --logs ${logs} glob:${out}/dagger/r[1234]/*/* --out ${out}/samples/r4
  - name: "round 4: fine-tune (3 seeds)"
    run: >-
      train ${vq} --data ${out}/samples/r4 --out ${out}/runs/r4 --seeds 0 1 2 --init ${out}/runs/r1 --set 'train.repeat={dagger: 10}' ${finetune}
      --set train.blocked_told=1.0
    env: {DRIVEBET_KERNELS: "1"}
  # --- round 5 (session 23): round 4's runs told towards a lane with a car alongside while closing in on a slow
  # leader (dagger/alongside-late.yaml: both placed 2-3 s in, after the history DAgger needs); round 4's fine-tune
  # (chosen on the dev probes: lane_change_blocked 73 -> 77 %, worst seed 56 -> 69) ---
  - name: "round 5: DAgger alongside-late, seed ${S}"
    each: seeds
    run: data dagger --planner vq+route=${out}/runs/r4/seed-${S} --scenario dagger/alongside-late.yaml --episodes 60 --seed ${r5} ${dagger} --label-every-s 0.5 --set route.draw_rate=1.0 --out ${out}/dagger/r5/s${S}/alongside-late
  - name: "round 5: build"
    run: ${build} --logs ${logs} glob:${out}/dagger/r[12345]/*/* --out ${out}/samples/r5
  - name: "round 5: fine-tune (3 seeds)"
    run: >-
      train ${vq} --data ${out}/samples/r5 --out ${out}/runs/r5 --seeds 0 1 2 --init ${out}/runs/r1 --set 'train.repeat={dagger: 10}' ${finetune}
      --set train.blocked_told=1.0
    env: {DRIVEBET_KERNELS: "1"}
  # --- the report (issue 27's done-when; every figure the worst of the three seeds) ---
  - name: "report: probes"
    run: eval probes --planner vq=${out}/runs/${report_round} --out ${out}/report/probes --no-progress
  - name: "report: open loop, the demo's test scenes"
    run: eval open-loop --data ${out}/samples/demo_commands --split test --planner vq=${out}/runs/${report_round} --samples 6 --set command=free --out ${out}/report/open_loop_demo
  - name: "report: open loop, the new test split"
    run: eval open-loop --data ${out}/samples/${report_round} --split test --planner vq=${out}/runs/${report_round} --samples 6 --set command=free --out ${out}/report/open_loop_new
  - name: "report: log replay, ${logset} ${mode}"
    each:
      - {logset: sumo, mode: non-reactive}
      - {logset: sumo, mode: reactive}
      - {logset: highway, mode: non-reactive}
      - {logset: highway, mode: reactive}
    run: eval replay --logs ${out}/logs/${logset} --split test --data ${out}/samples/demo --planner vq+route=${out}/runs/${report_round} --mode ${mode} --episodes ${replay_episodes} --workers 2 --out ${out}/report/replay_${logset}_${mode}
  # --- open loop on scenes of seeds no recording used: issue 27 asks SUMO's L2@3 s within 2x the new highway
  # scenes' (the issue's first measure: 1.65 m on 4 new SUMO scenes against 0.25 m on 20 new highway-fast ones) ---
  - name: "report: record SUMO, new seeds"
    run: data record-sumo --config sumo.yaml --scenes 8 --seed 20000 --workers 2 --out ${out}/logs/sumo_new
  - name: "report: record highway-env, new seeds"
    run: data record-highway --config highway-fast.yaml --episodes 20 --seed 20100 --workers 2 --set anticipate_s=1.5 --out ${out}/logs/highway_new
  - name: "report: build the new-seed scenes, ${logset}"
    each: [{logset: sumo_new}, {logset: highway_new}]
    run: data build --config samples-commands.yaml --set observation.lane_ends=true --split test --workers 2 --logs ${out}/logs/${logset} --out ${out}/samples/${logset}
  - name: "report: open loop, ${logset}"
    each: [{logset: sumo_new}, {logset: highway_new}]
    run: eval open-loop --data ${out}/samples/${logset} --split test --planner vq=${out}/runs/${report_round} --planner cv --samples 6 --set command=free --out ${out}/report/open_loop_${logset}
  # --- the hard suite last: the longest stage (6,601 s at 100 episodes on 2026-12-25), after every quicker figure ---
  - name: "report: hard suite"
    run: eval scenarios --suite hard --planner vq+route=${out}/runs/${report_round} --planner mlp=${out}/runs/mlp --episodes ${suite_episodes} --seed ${suite_seed} --workers 2 --no-progress --out ${out}/report/suite
