"""The demo's stage table: every stage's name, the folders it reads, the folder it writes and its command."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivebet.config import default_config_path
from eval.demo.config import DemoConfig, SourceStage

TRAIN_DONE = "train_done.json"


@dataclass
class Stage:
    """One step of the demo: ``drivebet COMMAND`` writes ``output`` from the ``inputs`` folders.

    Complete when ``output / done`` exists (then skipped on a rerun; ``done`` may be an absolute path). ``background``: run in a second
    process, waited for before the first stage whose ``inputs`` hold its ``output``. ``resume``: a
    training run's command when ``output`` holds a checkpoint (the run's own config; continue from the
    last checkpoint); a training stage is marked complete with ``train_done.json`` when it ends.
    """

    name: str
    command: list[str]
    output: Path
    done: str
    inputs: tuple[Path, ...] = ()
    background: bool = False
    resume: list[str] | None = None
    env: dict[str, str] | None = None   # environment variables set for this stage only (unless already set)


def demo_stages(cfg: DemoConfig, out: Path, base: Path) -> list[Stage]:
    """The stages of one demo into folder ``out``, in the order they run; configs named in ``cfg`` are
    looked up beside the demo config (folder ``base``), else in configs/."""
    recordings = _recording_stages(cfg, out, base)
    logs = tuple(s.output for s in recordings)
    samples = out / "samples"
    runs = {"vqbet": out / "runs" / "vqbet", "mlp": out / "runs" / "mlp"}
    stages = [
        *recordings,
        Stage("build samples", ["data", "build", "--config", resolve_config_name(cfg.samples, base),
                                "--logs", *map(str, logs), "--out", str(samples)], samples, "manifest.json", logs),
        # every training runs at a fixed thread count (train.threads: the configs' 1, the demo's 2), so its bits
        # do not depend on the machine's cores or on the job beside it (the C kernels: on the CPU's instruction set)
        _train_stage("train mlp", runs["mlp"], samples, resolve_config_name(cfg.mlp.config, base),
                     cfg.mlp.overrides, background=cfg.side_by_side, kernels=cfg.mlp.kernels),
        _train_stage("train vqbet", runs["vqbet"], samples, resolve_config_name(cfg.vqbet.config, base),
                     cfg.vqbet.overrides, kernels=cfg.vqbet.kernels),
    ]
    if cfg.dagger.episodes:
        runs["vqbet_dagger1"] = out / "runs" / "vqbet_dagger1"
        stages += _dagger_stages(cfg, out, base, logs, runs)
    stages += _evaluation_stages(cfg, out, base, samples, runs, logs)
    return stages


def _recording_stages(cfg: DemoConfig, out: Path, base: Path) -> list[Stage]:
    """highway-env (main, fast traffic, scripted cut-ins) and SUMO recordings; a source with count 0 is left out."""
    sources = [("record highway-env", "highway", "record-highway", cfg.highway, cfg.seed),
               ("record highway-env (fast traffic)", "highway_fast", "record-highway", cfg.highway_fast,
                cfg.highway_fast.seed),
               ("record highway-env (scripted cut-ins)", "highway_events", "record-highway", cfg.highway_events,
                cfg.highway_events.seed),
               ("record SUMO", "sumo", "record-sumo", cfg.sumo, cfg.seed)]
    return [Stage(name, _record_command(command, stage, seed, out / "logs" / folder, base), out / "logs" / folder,
                  "scenes.json")
            for name, folder, command, stage, seed in sources if stage.count]


def _dagger_stages(cfg: DemoConfig, out: Path, base: Path, logs: tuple[Path, ...],
                   runs: dict[str, Path]) -> list[Stage]:
    """DAgger round 1: the VQ-BeT drives and the expert labels, samples rebuilt with those labels, the VQ-BeT
    warm-started on them in the background."""
    d = cfg.dagger
    dagger_logs = out / "logs" / "dagger1"
    samples_d1 = out / "samples_dagger1"
    drive = ["data", "dagger", "--planner", f"vqbet={runs['vqbet']}", "--env", cfg.closed_loop.env, "--episodes",
             str(d.episodes), "--seed", str(d.seed), "--label-every-s", str(d.label_every_s),
             "--anticipate-s", str(d.anticipate_s), "--out",
             str(dagger_logs), "--config", resolve_config_name(cfg.closed_loop.config, base),
             "--workers", str(d.workers), "--no-progress", *_set_args(d.label_overrides)]
    build = ["data", "build", "--config", resolve_config_name(cfg.samples, base), "--logs", *map(str, logs),
             str(dagger_logs), "--out", str(samples_d1)]
    train = _train_stage("DAgger round 1: train", runs["vqbet_dagger1"], samples_d1,
                         resolve_config_name(cfg.vqbet.config, base),
                         [*cfg.vqbet.overrides, f"train.init={runs['vqbet']}", f"train.repeat={{dagger: {d.repeat}}}",
                          *d.overrides], background=True, reads=(runs["vqbet"],), kernels=cfg.vqbet.kernels)
    return [Stage("DAgger round 1: drive", drive, dagger_logs, "scenes.json", (runs["vqbet"],)),
            Stage("DAgger round 1: build", build, samples_d1, "manifest.json", (*logs, dagger_logs)),
            train]


def _evaluation_stages(cfg: DemoConfig, out: Path, base: Path, samples: Path, runs: dict[str, Path],
                       logs: tuple[Path, ...]) -> list[Stage]:
    """Behaviour probes, the open-loop report on the test split and closed-loop driving (and the DAgger round's)."""
    learned = {"vqbet": runs["vqbet"], "mlp": runs["mlp"]}
    probes = ["eval", "probes", *_planners(learned), "--out", str(out / "probes"),
              "--config", resolve_config_name(cfg.probes.config, base), "--no-progress"]
    with_d1 = {**learned, "cv": None, **({"vqbet_dagger1": runs["vqbet_dagger1"]} if "vqbet_dagger1" in runs else {})}
    open_loop = ["eval", "open-loop", "--data", str(samples), "--split", "test", "--out", str(out / "open_loop"),
                 "--config", resolve_config_name(cfg.open_loop.config, base), "--samples", str(cfg.open_loop.samples),
                 *_planners(with_d1)]
    stages = [Stage("behaviour probes", probes, out / "probes", "metrics.json", tuple(learned.values())),
              Stage("open-loop evaluation", open_loop, out / "open_loop", "metrics.json",
                    (samples, *(r for r in with_d1.values() if r is not None)))]
    c = cfg.closed_loop
    references = ["--planner", "expert", "--planner", "cv", *_planners({"mlp": runs["mlp"]})]
    stages.append(Stage("closed-loop driving",
                        _closed_loop_command(cfg, base, [*references, *_vqbet_drivers(c.select, runs["vqbet"])],
                                             samples, out / "closed_loop"),
                        out / "closed_loop", "metrics.json", (samples, runs["mlp"], runs["vqbet"])))
    stages += _hard_closed_loop_stages(cfg, out, base, samples, runs, logs)
    if "vqbet_dagger1" in runs:
        stages.append(Stage("closed-loop driving (DAgger round 1)",
                            _closed_loop_command(cfg, base, _vqbet_drivers(c.select, runs["vqbet_dagger1"]), samples,
                                                 out / "closed_loop_dagger1"),
                            out / "closed_loop_dagger1", "metrics.json", (samples, runs["vqbet_dagger1"])))
    return stages


def _hard_closed_loop_stages(cfg: DemoConfig, out: Path, base: Path, samples: Path, runs: dict[str, Path],
                             logs: tuple[Path, ...]) -> list[Stage]:
    """A slice of the scenario suite and one log replay of the recordings' test scenes, with the MLP and
    VQ-BeT (greedy, and with sample-and-select) beside the references."""
    learned = [*_planners({"mlp": runs["mlp"]}), *_vqbet_drivers(cfg.closed_loop.select, runs["vqbet"])]
    reads = (samples, runs["mlp"], runs["vqbet"])
    stages = []
    s = cfg.scenarios
    if s.scenarios:
        command = ["eval", "scenarios", "--suite", s.suite, *[a for n in s.scenarios for a in ("--scenario", n)],
                   *learned, "--data", str(samples), "--episodes", str(s.episodes), "--seed", str(s.seed),
                   "--out", str(out / "scenarios"), "--config", resolve_config_name(cfg.closed_loop.config, base),
                   "--workers", str(s.workers), "--no-progress"]
        stages.append(Stage("scenario suite (slice)", command, out / "scenarios", "metrics.json", reads))
    r = cfg.replay
    if r.episodes:
        command = ["eval", "replay", "--logs", *map(str, logs), "--data", str(samples), "--split", "test", *learned,
                   "--mode", r.mode, "--horizon-s", str(r.horizon_s), "--episodes", str(r.episodes),
                   "--out", str(out / "replay"), "--config", resolve_config_name(cfg.closed_loop.config, base),
                   "--workers", str(r.workers)]
        stages.append(Stage(f"log replay ({r.mode}, test scenes)", command, out / "replay", "metrics.json",
                            (*reads, *logs)))
    return stages


def _train_stage(name: str, run_dir: Path, samples: Path, config: str, overrides: list[str],
                 background: bool = False, reads: tuple[Path, ...] = (), kernels: str = "0") -> Stage:
    """`drivebet train` into ``run_dir`` from ``samples`` (and the runs its overrides name, ``reads``): afresh
    with ``config``, or resumed from its checkpoint; ``kernels``: its DRIVEBET_KERNELS."""
    argv = ["train", "--data", str(samples), "--out", str(run_dir)]
    return Stage(name, [*argv, "--config", config, *_set_args(overrides)], run_dir, TRAIN_DONE, (samples, *reads),
                 background=background, resume=[*argv, "--resume"], env={"DRIVEBET_KERNELS": kernels})


def _record_command(command: str, stage: SourceStage, seed: int, out: Path, base: Path) -> list[str]:
    """`drivebet data record-highway / record-sumo` arguments of one recording stage."""
    count = "--episodes" if command == "record-highway" else "--scenes"
    return ["data", command, "--config", resolve_config_name(stage.config, base), count, str(stage.count),
            "--seed", str(seed), "--workers", str(stage.workers), "--out", str(out), *_set_args(stage.overrides)]


def _closed_loop_command(cfg: DemoConfig, base: Path, planners: list[str], samples: Path, out: Path) -> list[str]:
    """`drivebet eval closed-loop` of the given ``--planner`` arguments on the demo's seeded episodes."""
    c = cfg.closed_loop
    return ["eval", "closed-loop", *planners, "--data", str(samples), "--env", c.env, "--episodes", str(c.episodes),
            "--seed", str(c.seed), "--out", str(out), "--config", resolve_config_name(c.config, base),
            "--workers", str(c.workers), *(["--video"] if c.video else []), *_set_args(c.overrides)]


def _vqbet_drivers(select: int, run: Path) -> list[str]:
    """The VQ-BeT, and with sample-and-select over ``select`` plans unless it is 0."""
    return ["--planner", f"vqbet={run}", *(["--planner", f"vqbet+select{select}={run}"] if select else [])]


def _planners(runs: dict[str, Path | None]) -> list[str]:
    """``--planner NAME=RUN`` per entry; a None run is the reference ``NAME`` itself."""
    return [a for name, run in runs.items() for a in ("--planner", name if run is None else f"{name}={run}")]


def _set_args(overrides: list[str]) -> list[str]:
    """Config overrides as a command's repeated ``--set KEY=VALUE`` arguments."""
    return [a for o in overrides for a in ("--set", o)]


def resolve_config_name(name: str, base: Path) -> str:
    """A config named in a demo or pipeline file: as given where that path exists, else relative to the file's
    folder ``base``, else configs/."""
    p = Path(name)
    if p.is_absolute() or p.is_file():
        return str(p)
    return str(base / p) if (base / p).is_file() else str(default_config_path(name))
