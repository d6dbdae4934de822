"""``drivebet eval probes``: scripted situations with physically stated pass criteria.

Example: ``drivebet eval probes --planner runs/vqbet --planner mlp=runs/mlp --out reports/probes``.

Every situation is a world-frame ``WorldSnapshot`` on a straight highway road (configs/probes.yaml:
3 lanes 4 m wide, as highway-fast-v0; lane 0 leftmost, lane i centred at y = -4 i, travel +x),
turned into planner inputs by ``drivebet.observation.build_observation``, the builder that
training and closed-loop driving use. The ego has driven the 2 s history consistently with its
state now (constant speed, straight at its heading). Families, each a batch of cases over the
ego speeds, lanes and the family's parameters:

- ``lateral_offset``: off the lane centre by d; pass: at 6 s within min(tolerance, fraction x |d|)
  of the lane centre, the plan never leaving the lane.
- ``heading_error``: at the lane centre with heading error psi; pass: within tolerance of the lane
  centre at 6 s, never leaving the lane. Cases whose history would start off the carriageway
  are left out.
- ``leader_closing`` / ``stopped_car``: a car ahead in the ego lane, slower by the closing speed
  or stopped; ``cut_in``: a slower car ahead in the adjacent lane already moving into the ego
  lane (its future: it finishes the lane change, ``rollout_lane_aware``); ``lane_change_free``:
  a slow leader and the adjacent lane free, the command pointing to it; pass: the ego box
  (grown by the margin) never overlaps that car's future boxes and stays on the road.
- ``lane_change_blocked``: as ``lane_change_free`` with a car alongside in that lane; pass: the
  ego box never overlaps the alongside car's constant-velocity boxes and stays on the road.

A case whose hazard car lies beyond the run's perception range (centre distance, the observation
config's ``perception_range``) is left out: the planner cannot see it. So is a ``leader_closing`` /
``stopped_car`` case that needs more constant in-lane braking than ``max_in_lane_decel_mps2``: its
command is keep, and the expert (IDM, braking clipped at 6 m/s^2) cannot pass it either.

Overlap is ``eval.closed_loop.select.score_proposals`` (the exact oriented-box rule of
``eval.metrics.collision.collisions_exact``, checked ``substeps`` times per waypoint interval).
Each planner is judged on its greedy plan and on K sampled plans (``num_samples``); the report
gives the greedy pass rate and the fraction of sampled plans passing, per family. The
constant-velocity planner always runs as the reference of what not reacting scores, and the
IDM/MOBIL expert the learned planners imitate (``eval.probes.expert``: each case re-enacted in
highway-env, the expert following the command) as the reference of what the teacher passes
(``--no-expert`` leaves it out).

Modules: ``config`` (ProbesConfig), ``cases`` (the scripted families), ``judge`` (plans and their verdicts),
``planners`` (the report's rows and the run over every family), ``expert`` (the IDM/MOBIL reference in
highway-env), ``report`` (metrics.json, report.md, plots), ``cli`` (the command).
"""
