"""Planner latency where it counts: the calls a control loop makes, as percentiles over many calls.

``compare_backends``: each planner's batch-1 greedy plan, batch-1 K sampled plans (one call) and
batch-256 greedy plans (throughput), each p50 / p90 / p99 over its calls. ``decision_budget``:
the closed-loop decision as the harness makes it (``eval.closed_loop.harness``), split into its
parts - the observation (``snapshot`` + ``build_observation`` of the live highway-env scene,
B = 1), the plan (greedy) and the tracking reference (``ego_to_world`` + ``reference_from_plan``)
- over live states of one episode driven at constant velocity, several calls per state.
Planners take turns in blocks of consecutive calls (``BLOCK`` plans, or one live state's decisions),
so a change in the machine's load hits all alike while no planner's call follows another planner's:
interleaved call by call, each call would find the other planner's weights in the caches (on the
2-core test machine that doubled onnxruntime's batch-1 VQ-BeT p50). Each turn starts with
``BLOCK_WARMUP`` untimed calls (decisions), so that a turn's first timed call does not follow another
planner's either (it times a planner's steady state, as a control loop calling it alone sees). Every figure is wall time of
this process at the torch / onnxruntime thread count set by the caller.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from data_tools.highway.env import SIM_HZ
from drivebet.errors import ConfigError
from drivebet.model.registry import is_reference_kind
from drivebet.observation import ObservationConfig, build_observation
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.frames import ego_to_world
from eval.closed_loop.lane_plan import distances_at
from eval.closed_loop.tracker import reference_from_plan
from eval.closed_loop.world import EgoTrack, HighwaySource, snapshot
from eval.planner_spec import RUNTIMES

PARTS = ("observation", "plan", "reference")
BLOCK = 50     # consecutive batch-1 calls of one planner before the next planner's turn
BLOCK_WARMUP = 3   # untimed calls at the start of each turn (not for the batch-256 calls: one already fills the caches)


def percentiles(seconds: list[float] | np.ndarray) -> dict[str, float]:
    """Wall times (s) -> their p50 / p90 / p99 in ms and how many there were."""
    ms = np.asarray(seconds, np.float64) * 1e3
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99), "calls": int(ms.size)}


def batch(obs: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The first ``n`` rows of each observation array, repeated cyclically when there are fewer."""
    rows = len(obs["ego_state"])
    idx = np.arange(n) % rows
    return {k: v[idx] for k, v in obs.items()}


def plan_calls(obs: dict[str, np.ndarray], k: int, batch_size: int) -> dict[str, tuple[dict[str, np.ndarray], dict]]:
    """The timed calls: name -> (observation, plan keyword arguments)."""
    one = batch(obs, 1)
    return {"greedy_b1": (one, {"greedy": True}),
            f"k{k}_b1": (one, {"num_samples": k, "seed": 0}),
            f"greedy_b{batch_size}": (batch(obs, batch_size), {"greedy": True})}


def compare_backends(planners: dict[str, Any], obs: dict[str, np.ndarray], k: int = 8, calls: int = 1000,
                     batch_size: int = 256, batch_calls: int = 20, warmup: int = 20,
                     progress: Callable[[], None] | None = None,
                     max_s: float | None = None) -> dict[str, dict[str, Any]]:
    """Time every planner (name -> object with ``plan``) on the calls of ``plan_calls``, taking turns in blocks
    of ``BLOCK`` calls: ``calls`` batch-1 calls and ``batch_calls`` batch-``batch_size`` calls each, after
    ``warmup`` untimed ones. ``max_s``: a planner's calls of one kind stop once they took ``max_s`` s in all
    (so a slow planner - DiTFlow-100 - gets fewer calls; each figure says how many).
    -> name -> call name -> ``percentiles``; the batch call adds ``throughput_per_s`` (plans/s at its p50)."""
    todo = plan_calls(obs, k, batch_size)
    big = f"greedy_b{batch_size}"
    for p in planners.values():
        for o, kw in todo.values():
            for _ in range(min(warmup, 3) if o is todo[big][0] else warmup):
                p.plan(o, **kw)
    times: dict[str, dict[str, list[float]]] = {n: {c: [] for c in todo} for n in planners}
    for start in range(0, calls, BLOCK):
        for name, p in planners.items():
            for call, (o, kw) in todo.items():
                n = min(BLOCK, calls - start) if call != big else min(BLOCK, batch_calls - start)
                spent = sum(times[name][call])
                if n > 0 and call != big and (max_s is None or spent < max_s):
                    for _ in range(BLOCK_WARMUP):
                        p.plan(o, **kw)
                for _ in range(max(n, 0)):
                    if max_s is not None and spent >= max_s:
                        break
                    t0 = time.perf_counter()
                    p.plan(o, **kw)
                    times[name][call].append(time.perf_counter() - t0)
                    spent += times[name][call][-1]
        if progress is not None:
            progress()
    out: dict[str, dict[str, Any]] = {}
    for name, per in times.items():
        out[name] = {c: percentiles(t) for c, t in per.items()}
        out[name][big]["throughput_per_s"] = batch_size / (out[name][big]["p50_ms"] / 1e3)
    return out


def live_states(obs_cfg: ObservationConfig, env_id: str = "highway-fast-v0", seed: int = 0, states: int = 50,
                cfg: ClosedLoopConfig | None = None):
    """Yield (world, track) at ``states`` successive replanning times of episode 0 of run seed ``seed``,
    the ego driving its lane at constant velocity through the stock traffic (the world is closed at the end)."""
    cfg = cfg or ClosedLoopConfig()
    world, _, _ = HighwaySource(env_id, cfg.env.for_env(env_id)).make(seed, 0)
    try:
        world.install_tracker(cfg.tracker)
        world.start()
        track = EgoTrack(obs_cfg.track_len)
        times = np.arange(1, obs_cfg.future_steps + 1) / obs_cfg.future_hz
        stride = round(obs_cfg.dt * SIM_HZ)
        state = world.ego_state()
        track.push(state)
        for i in range(states * cfg.steps_per_replan):
            if i % cfg.steps_per_replan == 0:
                yield world, track
                plan = world.lane_plan(distances_at(times, state[3]))
                world.follow(reference_from_plan(ego_to_world(plan, state[:3]), state[:3], state[3],
                                                 1.0 / obs_cfg.future_hz))
            done = world.step()
            state = world.ego_state()
            if (i + 1) % stride == 0:
                track.push(state)
            if done or world.crashed:
                break
    finally:
        world.close()


def decision_budget(planners: dict[str, Any], obs_cfg: ObservationConfig, env_id: str = "highway-fast-v0",
                    seed: int = 0, states: int = 50, calls_per_state: int = 20,
                    max_s: float | None = None) -> dict[str, dict[str, Any]]:
    """The closed-loop decision of each planner (name -> planner, all of one observation config), split into
    ``PARTS`` and their sum ``total``, each ``percentiles`` over ``states * calls_per_state`` decisions (at each
    live state the planners take turns, ``calls_per_state`` decisions each). ``max_s``: a planner whose timed
    decisions took ``max_s`` s in all makes no more."""
    times = {n: {p: [] for p in (*PARTS, "total")} for n in planners}
    spent = dict.fromkeys(planners, 0.0)                                  # s of timed decisions so far
    future_dt = 1.0 / obs_cfg.future_hz
    for world, track in live_states(obs_cfg, env_id, seed, states):
        state = world.ego_state()
        for name, planner in planners.items():
            if max_s is None or spent[name] < max_s:
                for _ in range(BLOCK_WARMUP):
                    planner.plan(build_observation(snapshot(world, track), world.geometry, obs_cfg), greedy=True)
            for _ in range(calls_per_state):
                if max_s is not None and spent[name] >= max_s:
                    break
                t0 = time.perf_counter()
                obs = build_observation(snapshot(world, track), world.geometry, obs_cfg)
                t1 = time.perf_counter()
                plan = planner.plan(obs, num_samples=1, greedy=True)
                t2 = time.perf_counter()
                traj = np.asarray(plan.trajectories[0, 0], np.float64)
                reference_from_plan(ego_to_world(traj, state[:3]), state[:3], state[3], future_dt)
                t3 = time.perf_counter()
                for part, dt in zip((*PARTS, "total"), (t1 - t0, t2 - t1, t3 - t2, t3 - t0), strict=True):
                    times[name][part].append(dt)
                spent[name] += t3 - t0
    return {name: {part: percentiles(t) for part, t in per.items()} for name, per in times.items()}


def format_latency(figures: dict[str, dict[str, Any]]) -> list[str]:
    """``compare_backends`` figures as table lines: p50 / p90 / p99 ms per call, and batch throughput."""
    calls = list(next(iter(figures.values())))
    head = (f"{'planner':<22}" + "".join(f" {c + ' p50/p90/p99 ms':>30}" for c in calls) + f" {'plans/s':>10}"
            + f" {'calls':>16}")
    lines = [head]
    for name, per in figures.items():
        cells = "".join(f" {per[c]['p50_ms']:>9.3f} {per[c]['p90_ms']:>9.3f} {per[c]['p99_ms']:>9.3f}" for c in calls)
        counts = "/".join(str(per[c]["calls"]) for c in calls)
        lines.append(f"{name:<22}{cells} {per[calls[-1]]['throughput_per_s']:>10.0f} {counts:>16}")
    return lines


def format_budget(figures: dict[str, dict[str, Any]]) -> list[str]:
    """``decision_budget`` figures as table lines: p50 (p99) ms of each part and of the whole decision."""
    lines = [f"{'planner':<22}" + "".join(f" {p + ' p50 (p99) ms':>26}" for p in (*PARTS, "total"))
             + f" {'calls':>6}"]
    for name, per in figures.items():
        lines.append(f"{name:<22}" + "".join(f" {per[p]['p50_ms']:>16.3f} ({per[p]['p99_ms']:>6.3f})"
                                             for p in (*PARTS, "total")) + f" {per['total']['calls']:>6}")
    return lines


def latency_report(specs: list, data: str | Path | None, k: int = 8, calls: int = 1000, batch_calls: int = 20,
                   env_id: str = "highway-fast-v0", runtimes: tuple[str, ...] = RUNTIMES,
                   budget: bool = True, max_s: float | None = None) -> tuple[dict[str, Any], list[str]]:
    """Every learned ``PlannerSpec`` of ``specs`` on every runtime side by side (``NAME RUNTIME``; an export
    folder - ``drivebet export`` - only on onnx, the one runtime it has): the ``compare_backends`` figures on
    the test split of ``data`` (the reference, cv, is left out), ratios of each p50 to the first VQ-BeT's on
    the last runtime, and with ``budget`` the ``decision_budget`` of each (the run's observation config; specs
    of other configs are timed each with its own). ``max_s``: each planner's time cap per kind of call
    (``compare_backends``, ``decision_budget``). -> (figures, table lines)."""
    from drivebet.export import is_export
    from drivebet.samples import OBS_KEYS, load_samples
    from eval.closed_loop.evaluate import observation_config

    learned = [s for s in specs if not s.is_reference]
    if not learned:
        return {}, []
    if data is None:
        raise ConfigError("latency: needs the samples folder the runs were trained on (--data)")
    on = {s.label: tuple(r for r in runtimes if r == "onnx" or not is_export(s.run)) for s in learned}
    planners = {f"{s.label} {r}": s.build(runtime=r) for s in learned for r in on[s.label]}
    figures = compare_backends(planners, load_samples(data, "test", limit=256, keys=OBS_KEYS), k, calls, 256,
                               batch_calls, max_s=max_s)
    ref = next((f"{s.label} {runtimes[-1]}" for s in learned
                if is_reference_kind(s.kind) and runtimes[-1] in on[s.label]), None)
    result: dict[str, Any] = {"reference": ref, "calls": calls, "batch_calls": batch_calls, "k": k,
                              "max_s": max_s, "plans": figures}
    lines = format_latency(figures)
    if ref is not None:
        result["p50_x_ref"] = {n: {c: per[c]["p50_ms"] / figures[ref][c]["p50_ms"] for c in per}
                               for n, per in figures.items()}
        lines.append(f"p50 as a multiple of {ref}'s ({', '.join(figures[ref])}):")
        lines += [f"  {n:<22} " + " ".join(f"{x:>7.2f}" for x in r.values()) for n, r in result["p50_x_ref"].items()]
    if budget:
        groups: dict[str, dict[str, Any]] = {}
        for s in learned:
            obs_cfg, _ = observation_config(s.run, data)
            key = repr(obs_cfg)
            groups.setdefault(key, {"cfg": obs_cfg, "planners": {}})["planners"].update(
                {f"{s.label} {r}": planners[f"{s.label} {r}"] for r in on[s.label]})
        result["decision"] = {}
        for g in groups.values():
            result["decision"].update(decision_budget(g["planners"], g["cfg"], env_id, states=50,
                                                      calls_per_state=max(1, calls // 50), max_s=max_s))
        lines += ["", f"closed-loop decision on {env_id} (B = 1, greedy):", *format_budget(result["decision"])]
    return result, lines
