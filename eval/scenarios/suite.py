"""Run a scenario suite: every planner on every scenario, one report.

Each scenario is one closed-loop evaluation (``eval.closed_loop.evaluate.evaluate``) of its world
source with the expert (the score's progress reference), the expert driven through the tracker (the
like-for-like reference of comfort and score) and constant velocity driven beside the asked planners. A scenario discriminates when the expert collides in at most ``EXPERT_MAX`` and
constant velocity in at least ``CV_MIN`` of its episodes (the suite's keep rule).
"""

from __future__ import annotations

from typing import Any

from drivebet.parallel import Backend
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec, evaluate
from eval.scenarios.config import Scenario

EXPERT_MAX = 0.01   # collision rate the expert may have on a kept scenario
CV_MIN = 0.20       # collision rate constant velocity must reach on a kept scenario


def with_references(specs: list[DriverSpec], tracked_expert: bool = True) -> list[DriverSpec]:
    """``specs`` with the expert, the tracked expert (``tracked_expert``) and constant velocity first, where
    not asked for already."""
    kinds = {s.kind for s in specs if not s.run}
    wanted = ("expert", "expert-tracked", "cv") if tracked_expert else ("expert", "cv")
    return [DriverSpec(k) for k in wanted if k not in kinds] + list(specs)


def discriminates(result: dict[str, Any]) -> dict[str, Any]:
    """The keep rule of one scenario's evaluation: expert and cv collision rates and the verdict."""
    rate = {label: d["aggregate"]["collision_rate"] for label, d in result["drivers"].items()}
    expert, cv = rate.get("expert"), rate.get("cv")
    keep = expert is not None and cv is not None and expert <= EXPERT_MAX and cv >= CV_MIN
    return {"expert_collision_rate": expert, "cv_collision_rate": cv, "discriminates": keep}


def hazard_rate(result: dict[str, Any]) -> float:
    """Fraction of all episodes (every driver) in which every scripted hazard fired (1.0 without hazards)."""
    eps = [m for d in result["drivers"].values() for m in d["episodes"]]
    fired = [all(e["fired"] for e in m["events"]) for m in eps]
    return sum(fired) / len(fired) if fired else 1.0


def run_suite(suite: str, scenarios: list[Scenario], specs: list[DriverSpec], episodes: int, seed: int,
              cfg: ClosedLoopConfig, backend: Backend | None = None, progress: bool = True) -> dict[str, Any]:
    """Evaluate ``specs`` (the references included: ``with_references``) on every scenario; the suite result
    (JSON-ready)."""
    drive = list(specs)
    out: dict[str, Any] = {"suite": suite, "episodes": episodes, "seed": seed, "scenarios": {},
                           "order": [s.name for s in scenarios], "drivers": [s.label for s in drive]}
    for scenario in scenarios:
        result = evaluate(drive, scenario.source(cfg), episodes, seed, scenario.closed_loop_config(cfg),
                          backend=backend, progress=progress)
        result["description"] = scenario.cfg.description
        result["scenario_config"] = str(scenario.path)
        result["keep"] = discriminates(result)
        result["hazards_fired"] = hazard_rate(result)
        out["scenarios"][scenario.name] = result
    return out
