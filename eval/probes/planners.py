"""The report's rows (a learned planner, the constant-velocity one or the expert) and the run over every family."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivebet.config import to_dict
from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig, observation_features
from drivebet.planner import planner_commands
from drivebet.road import RoadGeometry
from eval.planner_spec import check_labels, parse_planner_group, parse_planner_spec
from eval.probes.cases import ProbeCases, build_cases, probe_road
from eval.probes.config import COMMAND_FAMILY, FAMILIES, FORMAT, ExpertProbeConfig, ProbesConfig
from eval.probes.judge import family_seed, judge, plan_cases, summarise
from eval.seeds import with_seed_figures

NO_COMMAND = "no command input"   # a learned planner's command_following entry when its run reads no command


@dataclass
class ProbePlanner:
    """One row of the report: a learned or CV planner (``planner.plan(obs, ...)``), or for kind ``expert``
    the reference expert's ``ExpertProbeConfig``."""

    name: str
    kind: str
    run: str | None
    planner: Any
    obs_cfg: ObservationConfig

    def plan_family(self, cases: ProbeCases, geometry: RoadGeometry, cfg: ProbesConfig,
                    seed: int) -> tuple[np.ndarray, dict[str, Any]]:
        """(B, 1 + K, T, 3) ego-frame plans on one family, and figures of this planner's own for the report
        (the expert: its crashes in highway-env's own, unmargined, collision check)."""
        if self.kind == "expert":
            from eval.probes.expert import expert_plans

            plans, crashed = expert_plans(cases, geometry, self.obs_cfg, cfg, self.planner)
            return plans, {"highway_env_crashes": int(crashed.sum())}
        return plan_cases(self.planner, cases, geometry, self.obs_cfg, cfg, seed), {}

    @property
    def judged_on_commands(self) -> bool:
        """Whether ``command_following`` asks this planner: the references always (the expert follows the
        command, constant velocity ignores it: what ignoring it scores), a learned one when its run reads one."""
        return self.kind in ("cv", "expert") or bool(planner_commands(self.planner))

    def describe(self) -> dict[str, Any]:
        """metrics.json's entry: kind, run folder, and the expert's parameters."""
        return {"kind": self.kind, "run": self.run, **({"params": to_dict(self.planner)} if self.kind == "expert" else {})}


def load_probe_planners(planners: list[str], data: str | None, with_cv: bool,
                        expert: ExpertProbeConfig | None = None, runtime: str = "torch") -> list[ProbePlanner]:
    """The ``--planner`` specs (cv and expert allowed, a seed group as its runs), then the expert reference (unless ``expert`` is None or
    an expert spec is given) and the CV one (unless ``with_cv`` is false or a cv spec is given)."""
    from eval.closed_loop.evaluate import observation_config

    specs = [s for t in planners for s in parse_planner_group(t, expert=True)]
    kinds = {s.kind for s in specs}
    specs += [parse_planner_spec(k, expert=True) for k, on in (("expert", expert is not None), ("cv", with_cv))
              if on and k not in kinds]
    check_labels(specs)
    out = []
    for spec in specs:
        obs_cfg = observation_config(spec.run, data)[0] if spec.run is not None else ObservationConfig()
        if spec.kind == "expert":
            if expert is None:
                raise ConfigError(f"--planner {spec.text!r}: the expert reference is turned off (--no-expert)")
            planner = expert
        else:
            planner = spec.build(runtime=runtime, features=observation_features(obs_cfg),
                                 num_waypoints=obs_cfg.future_steps, dt=1.0 / obs_cfg.future_hz)
        out.append(ProbePlanner(spec.label, spec.kind, spec.run, planner, obs_cfg))
    return out


def run_probes(planners: list[ProbePlanner], cfg: ProbesConfig,
               progress: bool = True) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Every planner on every family -> (metrics, drawings: family -> cases, plans and verdicts per planner)."""
    from tqdm import tqdm

    road = probe_road(cfg)
    geometry = RoadGeometry(road)
    families: dict[str, Any] = {}
    drawings: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(planners) * len(FAMILIES), desc="probes", disable=not progress)
    for p in planners:
        waypoint_dt = 1.0 / p.obs_cfg.future_hz
        for family, cases in build_cases(cfg, p.obs_cfg).items():
            if family == COMMAND_FAMILY and not p.judged_on_commands:   # it cannot be told: n/a, not failed
                families.setdefault(family, {"criterion": cases.criterion, "planners": {}})["planners"][p.name] = {
                    "cases": len(cases.params), "n/a": NO_COMMAND}
                bar.update()
                continue
            plans, own = p.plan_family(cases, geometry, cfg, family_seed(cfg.seed, family))
            verdict = judge(cases, plans, geometry, cfg, waypoint_dt)
            fam = families.setdefault(family, {"criterion": cases.criterion, "planners": {}})
            fam["planners"][p.name] = {**summarise(cases, plans, verdict), **own}
            drawings.setdefault(family, {"cases": cases, "road": road, "geometry": geometry, "planners": {}})["planners"][p.name] = (
                plans, verdict["passed"])
            bar.update()
    bar.close()
    metrics = {"format": FORMAT, "version": 1, "config": to_dict(cfg),
               "planners": {p.name: p.describe() for p in planners}, "families": families}
    figures = {p.name: {f: fam["planners"][p.name] for f, fam in families.items()} for p in planners}
    return with_seed_figures(metrics, figures), drawings

