"""One way to name a planner on every command: the ``--planner SPEC`` grammar.

A spec is one of

- ``NAME=RUN``: the trained run folder RUN under the report label NAME; the model kind is read from
  ``RUN/config.json`` (field ``model``);
- ``RUN``: a run folder under its folder name;
- a reference: ``cv`` (constant velocity), ``expert`` (the highway-env IDM/MOBIL expert driving
  itself) or ``expert-tracked`` (the same expert's own 6 s rollout at every replan, executed through
  the tracker like every planner), the experts only where a command drives highway-env;
  ``NAME=cv`` / ``NAME=expert`` name one.

``cv`` and ``expert`` are references unless they hold a ``/`` or name a folder with a ``config.json``
(``./cv`` always means the folder). The name part takes options, in any order:
``NAME@STEPS`` sets the integration steps of a kind whose run config has a ``<kind>.steps`` setting
(DiTFlow's Euler steps: ``ditflow@10=runs/ditflow``), ``NAME+selectK`` drives closed-loop
sample-and-select over K plans (kinds that sample: ``MODEL_KINDS[kind].samples``;
``vqbet+select8=runs/vqbet``), ``NAME+route`` hands a command-conditioned run (``encoder.use_command``) the
route's command at every replan instead of free (``eval.closed_loop.route``; ``vqcmd+route=runs/vqcmd``),
``NAME+commitS`` holds a command-conditioned run's own lane changes for up to S s (``planner.commit_s`` for this
planner only, ``+commit0`` off: one call compares both; not with +selectK); these three only where a command drives
closed loop. The label is ``NAME[@STEPS][+selectK][+route][+commitS]``.

A seed group (a folder with ``seeds.json``, ``drivebet train --seeds``: ``drivebet.seed_group``) stands for its
runs: ``NAME=GROUP`` (or ``GROUP``, named after its folder) expands into one spec per seed run, in the file's
order, each with the options given, labelled ``NAME[@STEPS][+selectK][+route][+commitS]#S`` (``vq#0``, ``vq+select8#2``).
``#`` appears in no other label; ``eval.seeds`` groups the labels back (``vq+select8``) for the reports'
spread rows. A command that takes one planner (``data dagger``) refuses a group.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivebet.checkpoint import CONFIG_FILE
from drivebet.errors import ConfigError, DataError
from drivebet.io import read_json_object
from drivebet.model.registry import MODEL_KINDS, run_config_class
from drivebet.seed_group import SEED_GROUP_FILE, is_seed_group, read_seed_group

REFERENCES = ("cv", "expert", "expert-tracked")
EXPERTS = ("expert", "expert-tracked")   # references that only a command driving highway-env can run
RUNTIMES = ("torch", "onnx")         # --runtime: Planner.load's backend
SPEC_HELP = ("NAME=RUN (kind from RUN/config.json), RUN (named after its folder), or a reference: cv"
             "{expert}; options on the name: NAME@STEPS (DiTFlow integration steps){select}; repeatable")
ROUTE_HELP = (", NAME+route (a command-conditioned run told the route's left / right where it changes lanes), "
              "NAME+commitS (its own lane changes held up to S s: planner.commit_s for this planner)")
_NAME = re.compile(r"[A-Za-z0-9_.:-]+")
_OPTION = re.compile(r"@(?P<steps>\d+)|\+select(?P<select>\d+)|\+(?P<route>route)"
                     r"|\+commit(?P<commit>\d+(?:\.\d+)?)")


def spec_help(expert: bool = False, select: bool = False) -> str:
    """The ``--planner`` help text of a command that drives the expert / takes ``+selectK``, or not."""
    return SPEC_HELP.format(expert=", expert, expert-tracked" if expert else "",
                            select=", NAME+selectK (closed-loop sample-and-select over K plans)" + ROUTE_HELP
                            if select else "")


def add_runtime_argument(parser: argparse.ArgumentParser) -> None:
    """``--runtime torch|onnx``: what runs the learned planners' networks (``Planner.load(backend=...)``)."""
    parser.add_argument("--runtime", choices=RUNTIMES, default="torch",
                        help="what runs the learned planners' networks (default torch)")


def takes_steps(kind: str) -> bool:
    """Whether runs of ``kind`` have a ``<kind>.steps`` setting (integration steps, an inference setting)."""
    section = getattr(run_config_class(kind)(), kind, None)
    return dataclasses.is_dataclass(section) and any(f.name == "steps" for f in dataclasses.fields(section))


@dataclass(frozen=True)
class PlannerSpec:
    """A planner as a command names it: ``name`` (the label's base), ``kind`` (a ``MODEL_KINDS`` kind, ``cv``
    or ``expert``), ``run`` (the run folder of a learned kind, else None), ``steps`` (integration steps, or
    None for the run's own), ``select_k`` (closed-loop sample-and-select plans; 0 = off) and ``route`` (the
    route's commands handed over in closed loop), ``commit_s`` (s its own lane changes are held in closed loop:
    ``planner.commit_s`` for this planner; None: the config's), ``seed`` (the ``train.seed`` of a seed group's
    run, None outside a group). ``text`` is the spec as written, for error messages."""

    name: str
    kind: str
    run: str | None = None
    steps: int | None = None
    select_k: int = 0
    text: str = ""
    route: bool = False
    seed: int | None = None
    commit_s: float | None = None

    def __post_init__(self) -> None:
        where = f"--planner {self.text or self.label!r}"
        if self.kind not in REFERENCES and self.kind not in MODEL_KINDS:
            raise ConfigError(f"{where}: kind {self.kind!r} is not one of {[*REFERENCES, *MODEL_KINDS]}")
        if (self.run is None) != self.is_reference:
            raise ConfigError(f"{where}: {'a reference takes no' if self.is_reference else 'needs a'} run folder")
        if self.steps is not None and (self.is_reference or not takes_steps(self.kind) or self.steps < 1):
            raise ConfigError(f"{where}: @{self.steps} sets integration steps (>= 1), which a {self.kind} "
                              f"planner does not take (kinds that do: "
                              f"{[k for k in MODEL_KINDS if takes_steps(k)]})")
        if self.select_k and (self.is_reference or not MODEL_KINDS[self.kind].samples or self.select_k < 1):
            raise ConfigError(f"{where}: +select{self.select_k} needs a planner that samples K >= 1 different "
                              f"plans, not {self.kind} (kinds that do: "
                              f"{[k for k, v in MODEL_KINDS.items() if v.samples]})")
        if self.route and self.is_reference:
            raise ConfigError(f"{where}: +route hands a command-conditioned run the route's commands; {self.kind} "
                              f"reads none")
        if self.commit_s is not None and (self.is_reference or self.select_k or not self.commit_s >= 0):
            raise ConfigError(f"{where}: +commit{self.commit_s:g} holds a command-conditioned run's own lane changes "
                              f"(S >= 0 s), without +selectK; {self.kind}{' +select' if self.select_k else ''} "
                              f"cannot take it")

    @property
    def is_reference(self) -> bool:
        """cv or expert: no trained run."""
        return self.kind in REFERENCES

    @property
    def label(self) -> str:
        """The planner's name in reports: ``NAME[@STEPS][+selectK][+route][+commitS][#SEED]``."""
        return (self.name + ("" if self.steps is None else f"@{self.steps}")
                + (f"+select{self.select_k}" if self.select_k else "") + ("+route" if self.route else "")
                + ("" if self.commit_s is None else f"+commit{self.commit_s:g}")
                + ("" if self.seed is None else f"#{self.seed}"))

    @property
    def overrides(self) -> dict[str, Any]:
        """The run-config settings this spec changes at load (``Planner.load(overrides=...)``)."""
        return {} if self.steps is None else {f"{self.kind}.steps": self.steps}

    def build(self, device: str = "cpu", runtime: str = "torch",
              features: dict[str, list[dict[str, str]]] | None = None,
              num_waypoints: int = 12, dt: float = 0.5) -> Any:
        """The planner object (``plan(obs, num_samples, greedy, temperature, top_k, seed) -> Plan``): a run's
        ``drivebet.planner.Planner`` on ``device`` with ``runtime`` as its backend, or for ``cv`` an
        ``eval.planners.ConstantVelocityPlanner`` of ``num_waypoints`` waypoints ``dt`` s apart (its speed
        column found by name in ``features``, the manifest's; column 0 without them). ``expert`` has no
        planner object: a ConfigError."""
        if self.kind in EXPERTS:
            raise ConfigError(f"--planner {self.text or self.label!r}: {self.kind} drives only inside highway-env "
                              f"(eval closed-loop, eval scenarios, bench closed-loop; the expert also in eval "
                              f"probes); it cannot plan here")
        if self.kind == "cv":
            from eval.planners import ConstantVelocityPlanner

            if features is None:
                return ConstantVelocityPlanner(num_waypoints=num_waypoints, dt=dt)
            return ConstantVelocityPlanner.from_features(features, num_waypoints, dt)
        from drivebet.planner import Planner

        return Planner.load(self.run, device=device, backend=runtime, overrides=self.overrides)


def run_kind(run: str | Path) -> str:
    """The model kind of a run folder: ``config.json``'s field ``model``; a DataError naming the file when
    it is missing, corrupt or names no known kind."""
    path = Path(run) / CONFIG_FILE
    kind = read_json_object(path).get("model")
    if kind not in MODEL_KINDS:
        raise DataError(f"{path}: field 'model' is {kind!r}, expected one of {list(MODEL_KINDS)}")
    return kind


def _is_run(text: str) -> bool:
    return "/" in text or (Path(text) / CONFIG_FILE).is_file() or text not in REFERENCES


def parse_planner_spec(text: str, *, expert: bool = False, select: bool = False) -> PlannerSpec:
    """One ``--planner`` value -> its PlannerSpec (the module docstring has the grammar); a run's kind is read
    from its config.json now.

    ``expert``: the command can drive the highway-env expert; ``select``: it drives closed loop, where
    ``+selectK`` and ``+route`` mean something. Otherwise those are a ConfigError naming the spec, as are a
    malformed name, an option the kind cannot take and a run folder that does not exist."""
    where = f"--planner {text!r}"
    head, sep, target = _split(text)
    if not target or (sep and not head):
        raise ConfigError(f"{where}: expected NAME=RUN, RUN, or one of {list(REFERENCES)}")
    name, options = re.match(r"([^@+]*)(.*)", head).groups()
    steps, select_k, route, commit = None, 0, False, None
    for part in re.finditer(r"[@+][^@+]*", options):
        m = _OPTION.fullmatch(part.group())
        if m is None:
            raise ConfigError(f"{where}: option {part.group()!r} is none of @STEPS, +selectK, +route, +commitS")
        if m["steps"] is not None:
            steps = int(m["steps"])
        elif m["route"] is not None:
            route = True
        elif m["commit"] is not None:
            commit = float(m["commit"])
        else:
            select_k = int(m["select"])
    if (select_k or route or commit is not None) and not select:
        option = f"+select{select_k}" if select_k else "+route" if route else f"+commit{commit:g}"
        raise ConfigError(f"{where}: {option} is a closed-loop option (eval closed-loop, eval scenarios, "
                          f"eval replay, bench closed-loop, data dagger); this command does not drive")
    if _is_run(target):
        if is_seed_group(target):
            raise ConfigError(f"{where}: {target} is a seed group ({SEED_GROUP_FILE}); this command takes one run "
                              f"(name one of its seed-S folders)")
        if not Path(target).is_dir():
            raise ConfigError(f"{where}: {target} is neither a run folder nor one of {list(REFERENCES)}")
        kind, run = run_kind(target), target
        name = name if head else Path(os.path.abspath(target)).name
    else:
        kind, run = target, None
        name = name if head else target
    if kind in EXPERTS and not expert:
        raise ConfigError(f"{where}: this command cannot drive the highway-env expert (only eval closed-loop, "
                          f"bench closed-loop and eval probes do)")
    if head and not _NAME.fullmatch(name):
        raise ConfigError(f"{where}: name {name!r} must be letters, digits and _ . : - only")
    if "#" in name:
        raise ConfigError(f"{where}: folder name {name!r} holds '#', which marks a seed group's runs in labels; "
                          f"name it with NAME=RUN")
    return PlannerSpec(name, kind, run, steps, select_k, text, route, commit_s=commit)


def _split(text: str) -> tuple[str, str, str]:
    """(NAME with its options, "=" or "", the target) of a spec; a ``/`` left of ``=`` makes it all target (and
    malformed: a folder name holds no ``=``)."""
    head, sep, target = text.partition("=")
    return ("", sep, text) if not sep or "/" in head else (head, sep, target)


def parse_planner_group(text: str, *, expert: bool = False, select: bool = False) -> list[PlannerSpec]:
    """One ``--planner`` value -> its specs: one (``parse_planner_spec``), or for a seed group one per run,
    labelled ``...#S`` (the module docstring); a DataError naming ``seeds.json`` when the group file is bad."""
    head, sep, target = _split(text)
    if not (target and _is_run(target) and is_seed_group(target)):
        return [parse_planner_spec(text, expert=expert, select=select)]
    name = head if sep else Path(os.path.abspath(target)).name
    if not sep and not _NAME.fullmatch(name):
        raise ConfigError(f"--planner {text!r}: folder name {name!r} must be letters, digits and _ . : - only to "
                          f"be a label; name the group with NAME=GROUP")
    specs = []
    for seed, run in read_seed_group(target):
        spec = parse_planner_spec(f"{name}={run}", expert=expert, select=select)
        specs.append(dataclasses.replace(spec, seed=seed, text=text))
    return specs


def parse_planner_specs(texts: list[str] | None, *, expert: bool = False, select: bool = False) -> list[PlannerSpec]:
    """Every ``--planner`` value, in order, a seed group as its runs (``parse_planner_group``); at least one,
    and no two with one label."""
    specs = [s for t in texts or [] for s in parse_planner_group(t, expert=expert, select=select)]
    if not specs:
        raise ConfigError("--planner: give at least one planner (NAME=RUN, RUN, or cv)")
    check_labels(specs)
    return specs


def check_labels(specs: list[PlannerSpec]) -> None:
    """A ConfigError naming the first spec whose label another spec has too."""
    labels = [s.label for s in specs]
    for spec in specs:
        if labels.count(spec.label) > 1:
            raise ConfigError(f"--planner {spec.text or spec.label!r}: label {spec.label!r} is given twice in "
                              f"{labels}; name them apart with NAME=RUN")
