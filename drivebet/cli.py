"""The ``drivebet`` command: one entry point wiring every job's subcommand.

This is the one module allowed to import drivebet, data_tools and eval alike. Each
subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; it is imported only when invoked, so ``drivebet --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from drivebet.errors import DrivebetError

# (group, name) -> (module, one-line help)
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("data", "record-highway"): ("data_tools.highway.record", "record highway-env episodes with the IDM/MOBIL expert"),
    ("data", "record-sumo"): ("data_tools.sumo.record", "generate SUMO highway scenes and record them with libsumo"),
    ("data", "import-highd"): ("data_tools.highd.importer", "convert highD recordings (NN_*.csv, 25 Hz) into 10 Hz scene logs"),
    ("data", "build"): ("data_tools.build.cli", "scene logs -> ego-frame samples split by scene"),
    ("data", "inspect"): ("data_tools.inspect", "summarise (and plot) a scene-log or samples folder"),
    ("data", "verify"): ("data_tools.verify", "check a samples, scene-log or run folder's files against files.json"),
    ("data", "dagger"): ("eval.dagger", "DAgger: expert labels at the states a learned planner visits, as scene logs"),
    ("train",): ("drivebet.train.cli", "train a planner: VQ-BeT (RVQ-VAE, then GPT + heads) or a baseline kind"),
    ("export",): ("drivebet.export", "a trained run -> one ONNX graph + the config.json that plans with it alone"),
    ("eval", "open-loop"): ("eval.open_loop", "nuScenes-style open-loop L2 / collision / multimodality report"),
    ("eval", "closed-loop"): ("eval.closed_loop.cli", "drive highway-env episodes with a planner or reference driver"),
    ("eval", "scenarios"): ("eval.scenarios.cli", "closed-loop scenario suite: hazards and hard traffic, one report"),
    ("eval", "replay"): ("eval.replay.cli", "log-replay closed loop on any scene log, agents non-reactive or reactive (IDM)"),
    ("eval", "probes"): ("eval.probes.cli", "behaviour probes: scripted lane-keeping, leader, cut-in and lane-change cases"),
    ("eval", "compare"): ("eval.compare", "planners head to head: open loop, closed loop, latency, one report"),
    ("bench", "data"): ("eval.bench.data", "benchmark: SUMO states/s, highway-env steps/s, samples built/s"),
    ("bench", "model"): ("eval.bench.model", "benchmark: training samples/s, planning latency and throughput"),
    ("bench", "open-loop"): ("eval.bench.open_loop", "benchmark: metric throughput and open-loop evaluation time"),
    ("bench", "closed-loop"): ("eval.bench.closed_loop", "benchmark: closed-loop steps/s and planner share"),
    ("bench", "planners"): ("eval.bench.planners", "benchmark: latency, throughput, size and training time of planners"),
    ("demo",): ("eval.demo.cli", "the whole pipeline end to end: data, training, open- and closed-loop report"),
    ("pipeline",): ("eval.pipeline", "a YAML list of drivebet commands run once each, in order, resumable"),
}


def _usage(group: str | None = None) -> str:
    lines = ["usage: drivebet COMMAND [options]   (drivebet COMMAND --help for each)", "", "commands:"]
    for key, (_, text) in COMMANDS.items():
        if group is None or key[0] == group:
            lines.append(f"  {' '.join(key):<22} {text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    key = None
    for n in (2, 1):
        if tuple(argv[:n]) in COMMANDS:
            key = tuple(argv[:n])
            break
    if key is None:
        groups = {k[0] for k in COMMANDS if len(k) > 1}
        group = argv[0] if argv and argv[0] in groups else None
        print(_usage(group))
        helping = not argv or argv[0] in ("-h", "--help") or (group is not None and argv[1:2] in ([], ["-h"], ["--help"]))
        if not helping:
            print(f"\ndrivebet: error: unknown command {' '.join(argv[:2])!r}", file=sys.stderr)
            return 2
        return 0
    module_name, text = COMMANDS[key]
    parser = argparse.ArgumentParser(prog="drivebet " + " ".join(key), description=text)
    module = importlib.import_module(module_name)
    module.add_arguments(parser)
    args = parser.parse_args(argv[len(key):])
    try:
        return int(module.run(args) or 0)
    except DrivebetError as e:
        print(f"drivebet: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drivebet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
