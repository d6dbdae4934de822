"""``drivebet pipeline``: a YAML list of drivebet commands run in order into one folder, each once, resumable.

Example: ``drivebet pipeline configs/pipelines/planner.yaml --out planner --until "train VQ-BeT"``.

A pipeline file holds ``stages``: each a ``name`` and a ``run`` (one drivebet command line, without the leading
``drivebet``, that writes its ``--out`` folder inside the pipeline's folder). A stage may repeat over ``each``, a
list of variable mappings (or the name of one under the file's ``lists``): one stage per mapping, its variables
substituted in ``name`` and ``run``. Substitution is ``${NAME}`` or ``${NAME+N}`` / ``${NAME-N}`` (integer
arithmetic), from the stage's mapping, the file's ``vars`` and ``out`` (the ``--out`` folder); ``{...}`` without
``$`` is left alone (``--set 'train.repeat={dagger: 20}'``). A token ``glob:PATTERN`` becomes the sorted paths
matching PATTERN when the stage starts (the folders earlier stages wrote), and a config file named by its name
(``vqbet.yaml``, ``dagger/stopped-fast.yaml``) is looked up beside the pipeline file, then in configs/. ``env``
sets environment variables for that stage (``DRIVEBET_KERNELS: "1"``).

Each stage runs once: when its command succeeds, ``OUT/pipeline/stages/NAME.json`` records it (with the command)
and a rerun skips it; a stage whose recorded command differs from the file's is refused until its record is
removed. A training stage (``train``) interrupted after a checkpoint resumes (``--resume``); any other
interrupted stage reruns (every drivebet command writes its folder atomically). Wall seconds per stage are kept
in ``OUT/stages.json``; ``--list`` shows every stage, done or to do, with them.
"""

from __future__ import annotations

import argparse
import glob
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivebet.config import load_config, require
from drivebet.errors import ConfigError, DrivebetError
from drivebet.io import read_json_object, write_json
from eval.demo.runner import StageRunner
from eval.demo.stages import Stage, resolve_config_name

RECORDS = Path("pipeline") / "stages"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:([+-])(\d+))?\}")


@dataclass
class StageSpec:
    """One ``stages`` entry of a pipeline file, as written."""

    name: str = ""
    run: str = ""
    each: list[dict[str, Any]] | str | None = None   # variable mappings, or the name of one of the file's lists
    env: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        require(bool(self.name), "name", "missing (every stage has a name)")
        require(bool(self.run), "run", "missing (every stage runs one drivebet command)")


@dataclass
class PipelineFile:
    """A pipeline file (the module docstring): ``vars`` scalars, ``lists`` of variable mappings, ``stages``."""

    description: str = ""
    vars: dict[str, Any] = field(default_factory=dict)
    lists: dict[str, Any] = field(default_factory=dict)
    stages: list[StageSpec] = field(default_factory=list)

    def __post_init__(self) -> None:
        require(bool(self.stages), "stages", "must be a non-empty list")
        for k, v in self.vars.items():
            require(isinstance(v, (str, int, float)), f"vars.{k}", f"must be a string or number, got {v!r}")


@dataclass
class PipelineStage:
    """One expanded stage: ``argv`` is the command (``glob:`` tokens still unexpanded, config names resolved),
    ``text`` the same as the file writes it (what a stage's record is compared with), ``out`` its folder."""

    name: str
    argv: list[str]
    text: list[str]
    out: Path
    env: dict[str, str]

    def record(self, root: Path) -> Path:
        return root / RECORDS / (re.sub(r"[^A-Za-z0-9._-]+", "_", self.name).strip("_") + ".json")


def load_pipeline(path: str | Path, out: Path, overrides: dict[str, str] | None = None) -> list[PipelineStage]:
    """The stages of pipeline file ``path`` into folder ``out``, expanded, checked (``overrides``: ``--var`` values
    in place of the file's ``vars``): a ConfigError naming the file and the field for an unknown key, a missing
    name or command, an unknown variable, a command without ``--out`` or writing outside ``out``, two stages of
    one name or one folder."""
    path = Path(path)
    spec_file = load_config(path, PipelineFile)          # unknown keys, wrong types, missing name / run
    unknown = sorted(set(overrides or {}) - set(spec_file.vars))
    if unknown:
        raise ConfigError(f"--var {unknown[0]}: {path} has no such variable (vars: {', '.join(spec_file.vars)})")
    base_vars = {"out": str(out)}
    for k, v in spec_file.vars.items():
        base_vars[k] = _subst(str((overrides or {}).get(k, v)), base_vars, path, f"vars.{k}")
    stages: list[PipelineStage] = []
    for i, spec in enumerate(spec_file.stages):
        where = f"stages[{i}]"
        each = spec_file.lists.get(spec.each) if isinstance(spec.each, str) else spec.each or [{}]
        if each is None:
            raise ConfigError(f"{path}: {where}.each names list {spec.each!r}, which lists does not hold")
        if not isinstance(each, list) or not each or not all(isinstance(e, dict) for e in each):
            raise ConfigError(f"{path}: {where}.each must be a non-empty list of variable mappings")
        for j, local in enumerate(each):
            names = {**base_vars, **{str(k): str(v) for k, v in local.items()}}
            at = where + (f" (each[{j}])" if spec.each is not None else "")
            text = shlex.split(_subst(spec.run, names, path, f"{at}.run"))
            argv = [_config_token(t, path.parent) for t in text]
            stages.append(PipelineStage(_subst(spec.name, names, path, f"{at}.name"), argv, text,
                                        _out_of(argv, out, path, at), {str(k): str(v) for k, v in spec.env.items()}))
    _distinct(path, stages)
    return stages


def _subst(text: str, names: dict[str, str], path: Path, where: str) -> str:
    """``${NAME}`` / ``${NAME+N}`` / ``${NAME-N}`` replaced from ``names``."""
    def one(m: re.Match[str]) -> str:
        key, op, n = m.groups()
        if key not in names:
            raise ConfigError(f"{path}: {where}: unknown variable ${{{key}}} (known: {', '.join(sorted(names))})")
        if op is None:
            return names[key]
        try:
            value = int(names[key])
        except ValueError:
            raise ConfigError(f"{path}: {where}: ${{{key}{op}{n}}} needs an integer, {key} is {names[key]!r}") from None
        return str(value + int(n) if op == "+" else value - int(n))
    return _VAR.sub(one, text)


def _config_token(token: str, base: Path) -> str:
    """A YAML file named by its name (``vqbet.yaml``): as the demo resolves one (``resolve_config_name``)."""
    if not token.endswith((".yaml", ".yml")) or "=" in token:
        return token
    return resolve_config_name(token, base)


def _out_of(argv: list[str], out: Path, path: Path, where: str) -> Path:
    """The command's ``--out`` folder, which must lie inside the pipeline's folder ``out``."""
    if not argv:
        raise ConfigError(f"{path}: {where}.run is empty")
    if "--out" not in argv or argv.index("--out") == len(argv) - 1:
        raise ConfigError(f"{path}: {where}.run has no --out folder: `{shlex.join(argv)}`")
    folder = Path(argv[argv.index("--out") + 1])
    if not folder.resolve().is_relative_to(out.resolve()) or folder.resolve() == out.resolve():
        raise ConfigError(f"{path}: {where}.run writes --out {folder}, outside the pipeline's folder {out} "
                          f"(write it under ${{out}}/)")
    return folder


def _distinct(path: Path, stages: list[PipelineStage]) -> None:
    seen_names: dict[str, str] = {}      # record file name -> stage name
    seen_out: dict[Path, str] = {}
    for s in stages:
        key = s.record(Path()).name
        if key in seen_names:
            raise ConfigError(f"{path}: two stages are named {s.name!r}" if seen_names[key] == s.name else
                              f"{path}: stages {seen_names[key]!r} and {s.name!r} differ only in punctuation "
                              f"(both recorded as {key})")
        seen_names[key] = s.name
        key = s.out.resolve()
        if key in seen_out:
            raise ConfigError(f"{path}: stages {seen_out[key]!r} and {s.name!r} both write {s.out}")
        seen_out[key] = s.name


def expand_globs(stage: PipelineStage) -> list[str]:
    """The command with every ``glob:PATTERN`` token replaced by the sorted paths it matches now; a pattern that
    matches nothing is a ConfigError naming the stage."""
    argv: list[str] = []
    for token in stage.argv:
        if not token.startswith("glob:"):
            argv.append(token)
            continue
        matches = sorted(glob.glob(token[len("glob:"):]))
        if not matches:
            raise ConfigError(f"stage {stage.name!r}: {token} matches no path (has the stage that writes it run?)")
        argv.extend(matches)
    return argv


def is_done(stage: PipelineStage, root: Path) -> bool:
    """Whether the stage's record exists; a record of another command is a ConfigError (remove it to rerun)."""
    record = stage.record(root)
    if not record.is_file():
        return False
    recorded = read_json_object(record).get("pipeline_command")
    if recorded != stage.text:
        raise ConfigError(f"stage {stage.name!r} was done with another command ({record}: "
                          f"`{shlex.join(recorded or [])}`, the file now says `{shlex.join(stage.text)}`); remove "
                          f"{record} (and {stage.out}) to run it again")
    return True


def run_pipeline(stages: list[PipelineStage], root: Path, until: str | None = None) -> int:
    """Run every stage not yet done, in order, up to and including the first whose name contains ``until``;
    the number of stages run."""
    todo = stages[:_stop_index(stages, until) + 1]
    done = {s.name for s in todo if is_done(s, root)}     # a changed command is refused before anything runs
    runner = StageRunner(root, tag="pipeline")
    ran = 0
    for stage in todo:
        if stage.name in done:
            print(f"[pipeline] {stage.name}: done already, skipped", flush=True)
            continue
        argv = expand_globs(stage)
        train = argv[:1] == ["train"]
        runner.run_all([Stage(stage.name, argv, stage.out, str(stage.record(root)),
                              resume=[*argv, "--resume"] if train else None, env=stage.env or None)])
        write_json(stage.record(root), {"stage": stage.name, "pipeline_command": stage.text, "command": argv})
        ran += 1
    return ran


def _stop_index(stages: list[PipelineStage], until: str | None) -> int:
    if until is None:
        return len(stages) - 1
    for i, s in enumerate(stages):
        if until in s.name:
            return i
    raise ConfigError(f"--until {until!r}: no stage name contains it")


def stage_table(stages: list[PipelineStage], root: Path) -> str:
    """Every stage with its state (done / to do) and the wall seconds it took."""
    times = StageRunner(root, tag="pipeline").times
    rows = ["| # | stage | state | seconds | command |", "|---|---|---|---|---|"]
    for i, s in enumerate(stages, 1):
        try:
            state = "done" if is_done(s, root) else "to do"
        except DrivebetError:
            state = "done with another command"
        sec = f"{times[s.name]:.0f}" if state != "to do" and s.name in times else ""
        rows.append(f"| {i} | {s.name} | {state} | {sec} | `drivebet {shlex.join(s.argv)}` |")
    return "\n".join(rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="pipeline YAML (e.g. configs/pipelines/planner.yaml)")
    parser.add_argument("--out", required=True,
                        help="the pipeline's folder (every stage writes inside it); rerun to go on where it stopped")
    parser.add_argument("--until", default=None, metavar="TEXT",
                        help="stop after the first stage whose name contains TEXT")
    parser.add_argument("--var", action="append", default=[], metavar="NAME=VALUE",
                        help="one of the file's vars set to VALUE, e.g. --var suite_episodes=30 (repeatable)")
    parser.add_argument("--list", action="store_true",
                        help="print every stage (done / to do, seconds, command) and run nothing")


def _vars(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name.strip():
            raise ConfigError(f"--var {item!r}: expected NAME=VALUE")
        out[name.strip()] = value
    return out


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    stages = load_pipeline(args.file, out, _vars(args.var))
    if args.list:
        print(stage_table(stages, out))
        return 0
    ran = run_pipeline(stages, out, args.until)
    print(f"[pipeline] {ran} stage(s) run; {sum(s.record(out).is_file() for s in stages)} of {len(stages)} done")
    print(stage_table(stages, out))
    return 0
