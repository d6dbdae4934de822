"""``drivebet demo``: the whole pipeline in one command, resumable stage by stage.

record highway-env + SUMO -> build samples -> train VQ-BeT and the MLP baseline (side by side,
one thread each) -> one DAgger round (the VQ-BeT drives, the expert labels the states it visits,
samples rebuilt with those labels, VQ-BeT warm-started on them in a second process while the
behaviour probes (VQ-BeT, MLP, CV) run) -> open-loop report (VQ-BeT, its DAgger round, MLP, CV) ->
closed-loop episodes in highway-env
(expert, CV, MLP, VQ-BeT, VQ-BeT + sample-and-select; then the DAgger round's VQ-BeT) -> DIR/report.md.

Every stage is the CLI subcommand a user would run (called in-process, printed as it
runs), writing to its own folder under DIR. A stage whose output is complete is skipped
on a rerun; an interrupted training run resumes from its last checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import DataError, DrivebetError
from drivebet.io import read_json_object, write_json, write_text

STAGES_FILE = "stages.json"
STAGE_ORDER = ("record highway-env", "record highway-env (fast traffic)", "record highway-env (scripted cut-ins)",
               "record SUMO", "build samples", "train vqbet",
               "train mlp", "DAgger round 1: drive", "DAgger round 1: build", "DAgger round 1: train", "behaviour probes",
               "open-loop evaluation", "closed-loop driving", "closed-loop driving (DAgger round 1)")


@dataclass
class SourceStage:
    config: str = ""
    count: int = 4  # highway-env episodes or SUMO scenes
    workers: int = 2
    overrides: list[str] = field(default_factory=list)  # the recorder's --set KEY=VALUE


@dataclass
class FastTrafficStage(SourceStage):
    """More highway-env episodes with faster traffic (``traffic_speed``): ego speeds the default traffic never
    reaches. Their own run seed, so scene ids and traffic differ from the main recording's."""

    seed: int = 4000


@dataclass
class TrainStage:
    config: str = "vqbet.yaml"
    overrides: list[str] = field(default_factory=list)


@dataclass
class DaggerStage:
    episodes: int = 20       # episodes the trained VQ-BeT drives; 0 leaves the DAgger round out
    seed: int = 2000         # neither the recording's nor the closed-loop evaluation's traffic
    label_every_s: float = 1.0
    repeat: int = 20         # each DAgger sample is drawn this many times per epoch (train.repeat)
    workers: int = 2         # episodes driven in parallel
    # closed-loop config overrides of the labelling expert (``data dagger --set``): no random lane-change wishes,
    # so a label is what the expert does for a reason the observation shows
    label_overrides: list[str] = field(default_factory=lambda: ["expert.discretionary_rate=[0.0, 0.0]"])
    overrides: list[str] = field(default_factory=lambda: ["train.steps=1500", "train.lr=0.0002"])


@dataclass
class OpenLoopStage:
    config: str = "eval.yaml"
    samples: int = 6  # K sampled plans per test sample (minADE_K, ...)


@dataclass
class ProbesStage:
    config: str = "probes.yaml"


@dataclass
class ClosedLoopStage:
    config: str = "closed_loop.yaml"
    env: str = "highway-fast-v0"
    seed: int = 1000  # not the recording seed: closed-loop episodes must not replay training scenes
    episodes: int = 20
    select: int = 8  # K for VQ-BeT with sample-and-select; 0 leaves it out
    workers: int = 2
    video: bool = True
    overrides: list[str] = field(default_factory=list)


@dataclass
class DemoConfig:
    seed: int = 0
    highway: SourceStage = field(default_factory=lambda: SourceStage("highway.yaml", 24))
    highway_fast: FastTrafficStage = field(default_factory=lambda: FastTrafficStage("highway.yaml", 0))
    # episodes with scripted close cut-ins and slowdowns (``cut_in.*`` overrides): training data only (data build
    # keeps them out of val/test); their own run seed as well
    highway_events: FastTrafficStage = field(default_factory=lambda: FastTrafficStage("highway.yaml", 0, seed=5000))
    sumo: SourceStage = field(default_factory=lambda: SourceStage("sumo.yaml", 6))
    samples: str = "samples.yaml"
    vqbet: TrainStage = field(default_factory=TrainStage)
    mlp: TrainStage = field(default_factory=lambda: TrainStage("mlp.yaml"))
    side_by_side: bool = True  # train the MLP in a second process while VQ-BeT trains (one thread each: train.threads)
    dagger: DaggerStage = field(default_factory=DaggerStage)
    open_loop: OpenLoopStage = field(default_factory=OpenLoopStage)
    probes: ProbesStage = field(default_factory=ProbesStage)
    closed_loop: ClosedLoopStage = field(default_factory=ClosedLoopStage)

    def __post_init__(self):
        require(self.highway.count >= 1, "highway.count", "need at least one episode")
        require(self.sumo.count >= 0, "sumo.count", "must be >= 0")
        require(self.highway_fast.count >= 0, "highway_fast.count", "must be >= 0 (0: no fast-traffic episodes)")
        require(self.highway_fast.seed != self.seed, "highway_fast.seed",
                "must differ from the demo seed (its episodes would repeat the main recording's scene ids)")
        require(self.highway_events.count >= 0, "highway_events.count", "must be >= 0 (0: no scripted cut-ins)")
        require(self.highway_events.seed not in (self.seed, self.highway_fast.seed), "highway_events.seed",
                "must differ from the demo seed and highway_fast.seed (its scene ids would repeat theirs)")
        require(self.highway.count + self.sumo.count >= 3, "highway.count",
                "need >= 3 scenes in all (highway + sumo) so train, val and test each get one")
        require(self.open_loop.samples >= 1, "open_loop.samples", "must be >= 1")
        require(self.closed_loop.episodes >= 1, "closed_loop.episodes", "must be >= 1")
        require(self.closed_loop.select >= 0, "closed_loop.select", "must be >= 0")
        require(self.dagger.episodes >= 0, "dagger.episodes", "must be >= 0")
        require(self.dagger.repeat >= 1, "dagger.repeat", "must be >= 1")
        require(self.dagger.label_every_s > 0, "dagger.label_every_s", "must be > 0")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="demo folder; rerun with the same folder to reuse finished stages")
    parser.add_argument("--config", default=None, help="demo config YAML (default: configs/demo.yaml)")
    add_set_argument(parser, "closed_loop.episodes=10")


def run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else default_config_path("demo.yaml")
    cfg = load_config(path, DemoConfig, args.overrides)
    summary = run_demo(cfg, Path(args.out), path.parent)
    print("\n" + summary)
    return 0


def _resolve(name: str, base: Path) -> str:
    """A config named in the demo config: relative to the demo config's folder, else configs/."""
    p = Path(name)
    if p.is_absolute() or p.is_file():
        return str(p)
    return str(base / p) if (base / p).is_file() else str(default_config_path(name))


def _cli(argv: list[str]) -> None:
    from drivebet.cli import main

    print(f"\n$ drivebet {' '.join(argv)}", flush=True)
    rc = main(argv)
    if rc != 0:
        raise DrivebetError(f"demo stage `drivebet {' '.join(argv[:2])}` failed with exit code {rc}")


_Job = tuple[str, float, subprocess.Popen, Path, threading.Thread, list[float]]  # name, start, process, log, waiter, [exit]


class _Stages:
    """Runs named stages once: a stage whose ``done`` marker exists is skipped; wall times are kept.

    ``times`` holds the wall seconds each stage added to the demo; a stage run in the background
    (``start`` ... ``finish``) adds only the time the demo waited for it at ``finish``, and its own
    wall time goes to ``own`` — so the sum of ``times`` is the demo's wall time."""

    def __init__(self, out: Path):
        self.out = out
        self.path = out / STAGES_FILE
        saved = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.times: dict[str, float] = saved.get("added_s", saved)
        self.own: dict[str, float] = saved.get("own_s", {})

    def _save(self) -> None:
        write_json(self.path, {"added_s": self.times, "own_s": self.own})

    def run(self, name: str, done: Path, argv: list[str], always: bool = False) -> None:
        if done.exists() and not always:
            print(f"[demo] {name}: done already ({done}), skipped", flush=True)
            return
        print(f"[demo] {name} ...", flush=True)
        t0 = time.perf_counter()
        _cli(argv)
        self.times[name] = self.times.get(name, 0.0) * always + time.perf_counter() - t0
        self.own.pop(name, None)
        self._save()

    def start(self, name: str, done: Path, argv: list[str]) -> _Job | None:
        """Start ``drivebet ARGV`` as a second process (output to DIR/stage_logs/); None if done already."""
        if done.exists():
            print(f"[demo] {name}: done already ({done}), skipped", flush=True)
            return None
        log = self.out / "stage_logs" / (name.replace(" ", "_").replace(":", "") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        print(f"[demo] {name} in the background (output: {log}) ...\n$ drivebet {' '.join(argv)}", flush=True)
        t0 = time.perf_counter()
        with log.open("w") as f:
            proc = subprocess.Popen([sys.executable, "-m", "drivebet.cli", *argv], stdout=f, stderr=subprocess.STDOUT)
        ended: list[float] = []   # when the process exited: its own wall time, whenever the demo gets to wait
        waiter = threading.Thread(target=lambda: (proc.wait(), ended.append(time.perf_counter())), daemon=True)
        waiter.start()
        return name, t0, proc, log, waiter, ended

    def finish(self, job: _Job | None) -> None:
        """Wait for a background stage; a failure raises with its log's path."""
        if job is None:
            return
        name, t0, proc, log, waiter, ended = job
        t_wait = time.perf_counter()
        waiter.join()
        rc = proc.returncode
        if rc != 0:
            tail = "".join(log.read_text().splitlines(keepends=True)[-5:])
            raise DrivebetError(f"demo stage `{name}` failed with exit code {rc} (output: {log}):\n{tail}")
        self.times[name] = max(0.0, ended[0] - t_wait)
        self.own[name] = ended[0] - t0
        self._save()


def run_demo(cfg: DemoConfig, out: Path, base: Path) -> str:
    """Run (or finish) every stage into ``out``; write ``out/report.md``; return the summary table."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "demo_config.json", to_dict(cfg))
    st = _Stages(out)
    seed = str(cfg.seed)
    logs = [out / "logs" / "highway"]
    st.run("record highway-env", logs[0] / "scenes.json", _record_argv("record-highway", cfg.highway, seed, logs[0], base))
    for folder, label, stage in (("highway_fast", "fast traffic", cfg.highway_fast),
                                 ("highway_events", "scripted cut-ins", cfg.highway_events)):
        if stage.count:
            logs.append(out / "logs" / folder)
            st.run(f"record highway-env ({label})", logs[-1] / "scenes.json",
                   _record_argv("record-highway", stage, str(stage.seed), logs[-1], base))
    if cfg.sumo.count:
        logs.append(out / "logs" / "sumo")
        st.run("record SUMO", logs[-1] / "scenes.json", _record_argv("record-sumo", cfg.sumo, seed, logs[-1], base))
    samples = out / "samples"
    st.run("build samples", samples / "manifest.json",
           ["data", "build", "--config", _resolve(cfg.samples, base), "--logs", *map(str, logs), "--out", str(samples)])
    runs = {"vqbet": out / "runs" / "vqbet", "mlp": out / "runs" / "mlp"}
    # every training runs at its config's fixed thread count (train.threads: 1), so its bits do not depend
    # on the machine's cores or on the job beside it
    mlp_argv = _train_argv(runs["mlp"], samples, _resolve(cfg.mlp.config, base), cfg.mlp.overrides)
    mlp_job = st.start("train mlp", runs["mlp"] / "train_done.json", mlp_argv) if cfg.side_by_side else None
    _train(st, "train vqbet", runs["vqbet"], _train_argv(runs["vqbet"], samples, _resolve(cfg.vqbet.config, base),
                                                         cfg.vqbet.overrides))
    if cfg.side_by_side:
        st.finish(mlp_job)
        _mark_trained(runs["mlp"])
    else:
        _train(st, "train mlp", runs["mlp"], mlp_argv)
    d = cfg.dagger
    dagger_job = None
    if d.episodes:
        dagger_logs = out / "logs" / "dagger1"
        st.run("DAgger round 1: drive", dagger_logs / "scenes.json",
               ["data", "dagger", "--planner", f"vqbet={runs['vqbet']}", "--env", cfg.closed_loop.env, "--episodes",
                str(d.episodes), "--seed", str(d.seed), "--label-every-s", str(d.label_every_s), "--out",
                str(dagger_logs), "--config", _resolve(cfg.closed_loop.config, base), "--workers", str(d.workers),
                "--no-progress", *_set_args(d.label_overrides)])
        samples_d1 = out / "samples_dagger1"
        st.run("DAgger round 1: build", samples_d1 / "manifest.json",
               ["data", "build", "--config", _resolve(cfg.samples, base), "--logs", *map(str, logs),
                str(dagger_logs), "--out", str(samples_d1)])
        runs["vqbet_dagger1"] = out / "runs" / "vqbet_dagger1"
        d1_argv = _train_argv(runs["vqbet_dagger1"], samples_d1, _resolve(cfg.vqbet.config, base),
                              [*cfg.vqbet.overrides, f"train.init={runs['vqbet']}",
                               f"train.repeat={{dagger: {d.repeat}}}", *d.overrides])
        dagger_job = st.start("DAgger round 1: train", runs["vqbet_dagger1"] / "train_done.json", d1_argv)
    pr = out / "probes"      # runs while the DAgger round trains in its own process
    st.run("behaviour probes", pr / "metrics.json",
           ["eval", "probes", "--planner", f"vqbet={runs['vqbet']}", "--planner", f"mlp={runs['mlp']}",
            "--out", str(pr),
            "--config", _resolve(cfg.probes.config, base), "--no-progress"])
    ol = out / "open_loop"
    ol_argv = ["eval", "open-loop", "--data", str(samples), "--split", "test", "--out", str(ol),
               "--config", _resolve(cfg.open_loop.config, base), "--samples", str(cfg.open_loop.samples),
               "--planner", f"vqbet={runs['vqbet']}", "--planner", f"mlp={runs['mlp']}", "--planner", "cv"]
    if d.episodes:  # the round's figures are on the same test split (built without DAgger scenes)
        st.finish(dagger_job)
        _mark_trained(runs["vqbet_dagger1"])
        ol_argv += ["--planner", f"vqbet_dagger1={runs['vqbet_dagger1']}"]
    st.run("open-loop evaluation", ol / "metrics.json", ol_argv)
    cl = out / "closed_loop"
    c = cfg.closed_loop
    def drivers(vqbet: Path) -> list[str]:  # VQ-BeT, and with sample-and-select over c.select plans
        select = ["--planner", f"vqbet+select{c.select}={vqbet}"] if c.select else []
        return ["--planner", f"vqbet={vqbet}", *select]

    cl_argv = ["eval", "closed-loop", "--planner", "expert", "--planner", "cv", "--planner", f"mlp={runs['mlp']}",
               *drivers(runs["vqbet"]), "--data", str(samples), "--env", c.env,
               "--episodes", str(c.episodes), "--seed", str(c.seed), "--out", str(cl),
               "--config", _resolve(c.config, base), "--workers", str(c.workers)]
    if c.video:
        cl_argv.append("--video")
    cl_argv += _set_args(c.overrides)
    st.run("closed-loop driving", cl / "metrics.json", cl_argv)
    if d.episodes:
        cl_d1 = out / "closed_loop_dagger1"
        d1_argv = ["eval", "closed-loop", *drivers(runs["vqbet_dagger1"]), "--data", str(samples),
                   *cl_argv[cl_argv.index("--env"):]]
        d1_argv[d1_argv.index("--out") + 1] = str(cl_d1)
        st.run("closed-loop driving (DAgger round 1)", cl_d1 / "metrics.json", d1_argv)
    summary = summary_table(out)
    write_text(out / "report.md", _report(out, cfg, st, summary))
    print(f"[demo] wrote {out / 'report.md'}", flush=True)
    return summary


def _train_argv(run_dir: Path, samples: Path, config: str, overrides: list[str]) -> list[str]:
    """`drivebet train` arguments for ``run_dir``: resume its checkpoint, or start it afresh."""
    argv = ["train", "--data", str(samples), "--out", str(run_dir)]
    if (run_dir / "checkpoint").exists():
        return argv + ["--resume"]  # the run's own config; continue from the last checkpoint
    if run_dir.exists() and not (run_dir / "train_done.json").exists():
        shutil.rmtree(run_dir)  # interrupted before its first checkpoint: nothing to keep
    return [*argv, "--config", config, *_set_args(overrides)]


def _record_argv(command: str, stage: SourceStage, seed: str, out: Path, base: Path) -> list[str]:
    """`drivebet data record-highway / record-sumo` arguments of one recording stage."""
    count = "--episodes" if command == "record-highway" else "--scenes"
    return ["data", command, "--config", _resolve(stage.config, base), count, str(stage.count), "--seed", seed,
            "--workers", str(stage.workers), "--out", str(out), *_set_args(stage.overrides)]


def _set_args(overrides: list[str]) -> list[str]:
    """Config overrides as a command's repeated ``--set KEY=VALUE`` arguments."""
    return [a for o in overrides for a in ("--set", o)]


def _mark_trained(run_dir: Path) -> None:
    if not (run_dir / "train_done.json").exists():
        write_json(run_dir / "train_done.json", {"run": str(run_dir)})


def _train(st: _Stages, name: str, run_dir: Path, argv: list[str]) -> None:
    st.run(name, run_dir / "train_done.json", argv)
    _mark_trained(run_dir)


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DataError(f"{path}: missing (the stage that writes it did not finish)")
    return read_json_object(path)


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def summary_table(out: Path) -> str:
    """Markdown tables of the headline figures of a finished demo folder."""
    ol = _read(out / "open_loop" / "metrics.json")
    lines = ["Open loop, test split (L2 in m; UniAD convention = L2 at t; ST-P3 convention = L2 averaged up to t; "
             "collision = exact rule (oriented boxes, our default; the ST-P3 grid rule is in the open-loop report), "
             "% of valid samples, averaged up to t):", "",
             "| planner | L2@1s | L2@2s | L2@3s | Avg (UniAD) | Avg (ST-P3) | L2@6s | Avg6 (UniAD) | ADE | minADE_K | "
             "miss rate % | collision Avg % | collision Avg6 % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in ol["planners"].items():
        at, avg = m["l2_m"]["at_t"], m["l2_m"]["avg_up_to_t"]
        col = m.get("collision_exact_pct", {}).get("avg_up_to_t", {})
        mm = m["multimodal"]
        lines.append(f"| {name} | {_fmt(at['1s'])} | {_fmt(at['2s'])} | {_fmt(at['3s'])} | {_fmt(at['Avg'])} | "
                     f"{_fmt(avg['Avg'])} | {_fmt(at['6s'])} | {_fmt(at['Avg6'])} | {_fmt(mm['ade_m'])} | "
                     f"{_fmt(mm['min_ade_m'])} (K={mm['K']}) | {_fmt(mm['miss_rate_pct'], 1)} | "
                     f"{_fmt(col.get('Avg'))} | {_fmt(col.get('Avg6'))} |")
    if (out / "probes" / "metrics.json").is_file():  # demo folders from before the probes stage lack it
        from eval.probes import pass_rate_table

        lines += ["", "Behaviour probes (scripted cases, criteria in [probes/report.md](probes/report.md); "
                  "greedy pass rate / fraction of sampled plans passing):", "",
                  *pass_rate_table(_read(out / "probes" / "metrics.json"))]
    cl = _read(out / "closed_loop" / "metrics.json")
    lines += ["", f"Closed loop, {cl.get('env', 'highway-env')} (per-driver means over the same seeded episodes; "
              "score: nuPlan-style, progress relative to the expert):", "",
              "| driver | episodes | collision rate [95% Wilson] | mean speed m/s | progress m | score | comfort | "
              "lane changes | fallbacks |", "|---|---|---|---|---|---|---|---|---|"]
    rows = list(cl["drivers"].items())
    if (out / "closed_loop_dagger1" / "metrics.json").is_file():
        rows += [(f"{label} (DAgger round 1)", d)            # its expert row repeats the one above: left out
                 for label, d in _read(out / "closed_loop_dagger1" / "metrics.json")["drivers"].items()
                 if label not in cl["drivers"] or label.startswith("vqbet")]
    for label, d in rows:
        a = d["aggregate"]
        lo, hi = a["collision_rate_ci95"]
        lines.append(f"| {label} | {a['episodes']} | {100 * a['collision_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] | "
                     f"{_fmt(a['mean_speed'], 1)} | {_fmt(a['mean_progress_m'], 0)} | {_fmt(a.get('score'))} | "
                     f"{100 * a['comfort_rate']:.0f}% | {_fmt(a['mean_lane_changes'], 1)} | {a['fallbacks']} |")
    return "\n".join(lines)


def _report(out: Path, cfg: DemoConfig, st: _Stages, summary: str) -> str:
    gifs = sorted(p.relative_to(out).as_posix() for p in out.glob("closed_loop*/**/*.gif"))
    plots = sorted(p.relative_to(out).as_posix() for p in out.glob("*_loop*/**/*.png"))
    times = st.times
    total = sum(times.values())
    stage_rows = "\n".join(f"| {k} | {times[k]:.0f} |" + (f" in the background: {st.own[k]:.0f} s of its own |"
                                                            if k in st.own else " |")
                           for k in STAGE_ORDER if k in times)
    parts = [
        "# drivebet demo report", "",
        f"Recording/build/training seed {cfg.seed}; closed-loop episodes seeded from {cfg.closed_loop.seed} "
        f"({cfg.closed_loop.env}, traffic the recordings never saw). Every figure below can be reproduced stage by stage with the commands printed by "
        "`drivebet demo` (also in the linked reports).", "",
        "## Summary", "", summary, "",
        "## Reports", "",
        "- [open-loop report](open_loop/report.md) (nuScenes layout, both L2 conventions, every collision rule, "
        "multimodality) — [metrics.json](open_loop/metrics.json)",
        "- [behaviour probes](probes/report.md) (scripted lane-keeping, leader, cut-in and lane-change cases; "
        "one BEV plot per family) — [metrics.json](probes/metrics.json)",
        "- [closed-loop report](closed_loop/report.md) — [metrics.json](closed_loop/metrics.json)",
        "- training logs: [VQ-BeT](runs/vqbet/log.jsonl), [MLP](runs/mlp/log.jsonl)"
        + (", [VQ-BeT DAgger round 1](runs/vqbet_dagger1/log.jsonl); DAgger round 1 closed loop: "
           "[report](closed_loop_dagger1/report.md)" if (out / "runs" / "vqbet_dagger1").is_dir() else ""), "",
        "## Plots", "", *[f"![{p}]({p})" for p in plots], "",
        "## Episodes", "", *([f"![{g}]({g})" for g in gifs] or ["(no video: closed_loop.video is off)"]), "",
        "## Stage wall times", "", "Seconds each stage added to the demo's wall time (a stage run in a second process "
        "adds only the time the demo waited for it).", "",
        "| stage | seconds | |", "|---|---|---|", stage_rows, f"| **total** | {total:.0f} | |", "",
    ]
    return "\n".join(parts)
