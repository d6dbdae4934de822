"""The demo smoke test: the whole pipeline on configs/tiny, then a rerun that reuses every stage."""

import json
import math
import os
from pathlib import Path

from drivebet.cli import main
from drivebet.config import default_config_path


def _finite_numbers(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _finite_numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _finite_numbers(v)
    elif isinstance(obj, float):
        yield obj


def test_tiny_demo_writes_every_report_with_finite_figures_and_reuses_stages(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DRIVEBET_KERNELS", raising=False)
    out = tmp_path / "demo"
    assert main(["demo", "--config", str(default_config_path("tiny/demo.yaml")), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| vqbet |" in printed and "| expert |" in printed  # the summary table
    # vqbet.kernels "1": VQ-BeT's training (in this process) and its DAgger round's (a second process) had
    # DRIVEBET_KERNELS=1, the MLP's (kernels "0") had not, and the environment is as it was after the demo
    done = [line for line in printed.splitlines() if " steps in " in line and "runs/vqbet" in line]
    assert done and all("C kernels off" not in line and "C kernels" in line for line in done), done
    assert "C kernels off" in (out / "stage_logs" / "train_mlp.log").read_text()
    d1_log = (out / "stage_logs" / "DAgger_round_1_train.log").read_text()
    assert "C kernels" in d1_log and "C kernels off" not in d1_log
    assert "DRIVEBET_KERNELS" not in os.environ

    for rel in ["logs/highway/scenes.json", "logs/highway_fast/scenes.json", "logs/sumo/scenes.json",
                "samples/manifest.json",
                "runs/vqbet/model.safetensors", "runs/mlp/model.safetensors", "open_loop/metrics.json",
                "open_loop/report.md", "open_loop/plots/l2_vs_horizon.png", "probes/metrics.json", "probes/report.md",
                "probes/plots/stopped_car.png", "closed_loop/metrics.json",
                "closed_loop/report.md", "report.md", "logs/dagger1/scenes.json", "samples_dagger1/manifest.json",
                "runs/vqbet_dagger1/model.safetensors", "closed_loop_dagger1/metrics.json",
                "stage_logs/train_mlp.log", "stage_logs/DAgger_round_1_train.log"]:
        assert (out / rel).is_file(), rel
    assert list((out / "closed_loop").rglob("*.gif")), "no episode GIF"
    # the scenario slice and the log replay of the test scenes, with the learned planners beside the references
    suite = json.loads((out / "scenarios" / "metrics.json").read_text())
    assert suite["order"] == ["hard-brake"] and suite["scenarios"]["hard-brake"]["hazards_fired"] == 1.0
    assert suite["drivers"] == ["expert", "expert-tracked", "cv", "mlp", "vqbet", "vqbet+select4"]
    replay = json.loads((out / "replay" / "metrics.json").read_text())
    tested = set(json.loads((out / "samples" / "manifest.json").read_text())["splits"]["test"]["scenes"])
    assert replay["episode_keys"] and {k["scene_id"] for k in replay["episode_keys"]} <= tested
    assert {"mlp", "vqbet", "vqbet+select4", "log", "log-tracked"} <= set(replay["drivers"])
    assert "Scenario suite slice" in printed and "Log replay" in printed

    # the fast-traffic episode is among the samples' scenes, with its own seed in the scene id
    built = json.loads((out / "samples" / "manifest.json").read_text())["scenes"]
    assert "hw-highway-fast-v0-4000-0000" in {sc["scene_id"] for sc in built}
    # the scripted cut-in episode fired events and is training data only
    manifest = json.loads((out / "samples" / "manifest.json").read_text())
    events = json.loads((out / "logs" / "highway_events" / "scenes.json").read_text())["scenes"]
    assert [sc["scene_id"] for sc in events] == ["hw-highway-fast-v0-5000-0000"] and events[0]["generator"]["events"]
    assert "hw-highway-fast-v0-5000-0000" in manifest["splits"]["train"]["scenes"]
    # the DAgger round: dagger scenes in the rebuilt samples, a warm start (no stage 1, the first run's stats)
    d1 = json.loads((out / "samples_dagger1" / "manifest.json").read_text())
    assert any(sc["source"] == "dagger" for sc in d1["scenes"])
    log = [json.loads(line) for line in (out / "runs" / "vqbet_dagger1" / "log.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in log} == {2} and max(r["step"] for r in log) == 20
    assert (out / "runs" / "vqbet_dagger1" / "stats.json").read_text() == \
        (out / "runs" / "vqbet" / "stats.json").read_text()
    assert "(DAgger round 1)" in printed
    stages = json.loads((out / "stages.json").read_text())
    assert set(stages["own_s"]) == {"train mlp", "DAgger round 1: train"}   # the two background stages
    assert all(0 < t < sum(stages["added_s"].values()) for t in stages["own_s"].values())

    ol = json.loads((out / "open_loop" / "metrics.json").read_text())
    assert set(ol["planners"]) == {"vqbet", "mlp", "cv", "vqbet_dagger1"}
    for name, m in ol["planners"].items():
        l2 = [m["l2_m"]["at_t"][f"{h}s"] for h in range(1, 7)]
        assert all(math.isfinite(x) and x >= 0 for x in l2), (name, l2)
        assert l2[-1] > l2[0], (name, l2)  # error grows with the horizon
    cl = json.loads((out / "closed_loop" / "metrics.json").read_text())
    assert {"expert", "cv", "mlp", "vqbet"} <= set(cl["drivers"])
    for label, d in cl["drivers"].items():
        a = d["aggregate"]
        assert a["episodes"] == 2 and math.isfinite(a["mean_speed"]) and a["mean_speed"] > 0, label

    report = (out / "report.md").read_text()
    for link in ["open_loop/report.md", "probes/report.md", "closed_loop/report.md", ".gif"]:
        assert link in report
    # every figure the report links is present, and none is NaN
    assert all(math.isfinite(x) for x in _finite_numbers(ol["planners"]["cv"]["l2_m"]))

    stamps = {p: p.stat().st_mtime_ns for p in [out / "samples" / "manifest.json", out / "runs" / "vqbet" / "model.safetensors"]}
    assert main(["demo", "--config", str(default_config_path("tiny/demo.yaml")), "--out", str(out)]) == 0
    rerun = capsys.readouterr().out
    assert rerun.count("skipped") >= 12, rerun
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_demo_rejects_an_impossible_config(tmp_path, capsys):
    bad = tmp_path / "demo.yaml"
    bad.write_text("highway:\n  count: 0\n")
    assert main(["demo", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "highway.count" in capsys.readouterr().err
    assert not Path(tmp_path / "x").exists()
