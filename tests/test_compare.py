"""``drivebet bench planners`` and ``drivebet eval compare`` on tiny runs of every kind, from recorded episodes."""

import json

import pytest
import yaml
from tiny_pipeline import record_and_build

from drivebet import Planner
from drivebet.cli import main
from drivebet.config import default_config_path

KINDS = ("vqbet", "ditflow", "bet", "arbet")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(samples folder with train/val/test scenes, {kind: run}) from 3 tiny highway-fast-v0 episodes."""
    root = tmp_path_factory.mktemp("compare")
    record_and_build(root, 3, "{train: 0.34, val: 0.33, test: 0.33}")
    runs = {}
    for kind in KINDS:
        runs[kind] = root / kind
        assert main(["train", "--config", str(default_config_path(f"tiny/{kind}.yaml")), "--data",
                     str(root / "samples"), "--out", str(runs[kind]), "--set", "train.steps=30",
                     "--set", "train.rvq_steps=30"]) == 0
    return root / "samples", runs


def _planner_args(runs, steps):
    """--planner NAME=RUN for every kind, the ditflow run once per Euler step count (ditflow@STEPS=RUN)."""
    names = ["vqbet", *(f"ditflow@{n}" for n in steps), "bet", "arbet"]
    return [a for name in names for a in ("--planner", f"{name}={runs[name.split('@')[0]]}")]


def test_bench_planners_times_every_planner_against_vqbet(trained, tmp_path, capsys):
    samples, runs = trained
    out = tmp_path / "bench.json"
    assert main(["bench", "planners", *_planner_args(runs, (10, 100)), "--data", str(samples), "--repeats", "2",
                 "--batch-repeats", "1", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    result = json.loads(out.read_text())
    names = [r["name"] for r in result["rows"]]
    assert names == ["vqbet", "ditflow@10", "ditflow@100", "bet", "arbet"] and result["reference"] == "vqbet"
    rows = {r["name"]: r for r in result["rows"]}
    assert rows["vqbet"]["latency1_x_ref"] == 1.0 and rows["vqbet"]["throughput_x_ref"] == 1.0
    assert rows["ditflow@100"]["steps"] == 100
    assert rows["ditflow@100"]["latency1_ms"] > 3 * rows["ditflow@10"]["latency1_ms"]   # 10x the passes
    for kind in KINDS:
        row = rows[kind if kind != "ditflow" else "ditflow@10"]
        best = json.loads((runs[kind] / "best.json").read_text())
        assert row["best_step"] == best["step"] and row["train_wall_s_to_best"] == best["wall_s"] > 0
        assert row["parameters"] == sum(p.numel() for p in Planner.load(runs[kind]).model.parameters())
        assert row["latency1_ms"] > 0 and row["latency_k_ms"] > 0 and row["throughput_per_s"] > 0
    assert "| ditflow@100 | ditflow |" in table and "x vqbet)" in table


def test_bench_planners_rejects_steps_on_a_kind_without_them(trained, capsys):
    samples, runs = trained
    assert main(["bench", "planners", "--planner", f"v@10={runs['vqbet']}", "--data", str(samples)]) == 2
    assert f"--planner 'v@10={runs['vqbet']}': @10 sets integration steps" in capsys.readouterr().err


def test_compare_writes_one_report_from_open_loop_closed_loop_and_bench(trained, tmp_path):
    samples, runs = trained
    cl = tmp_path / "closed_loop.yaml"
    cfg = yaml.safe_load(default_config_path("tiny/closed_loop.yaml").read_text())
    cl.write_text(yaml.safe_dump({**cfg, "duration_s": 3.0}))
    out = tmp_path / "report"
    assert main(["eval", "compare", *_planner_args(runs, (2, 4)), "--data", str(samples), "--out", str(out),
                 "--eval-config", str(default_config_path("tiny/eval.yaml")), "--closed-loop-config", str(cl),
                 "--episodes", "1", "--select", "2", "--repeats", "2",
                 "--batch-repeats", "1", "--skip", "ditflow@4+select2", "--no-progress"]) == 0
    names = ["vqbet", "ditflow@2", "ditflow@4", "bet", "arbet"]
    assert sorted(p.name for p in out.iterdir()) == ["closed_loop", "latency.png", "metrics.json", "open_loop",
                                                     "report.md"]   # no copied run folders
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["name"] for r in metrics["rows"]] == names
    drivers = metrics["closed_loop"]["drivers"]
    assert sorted(drivers) == sorted(["expert", *names, *(f"{n}+select2" for n in names if n != "ditflow@4")])
    assert "closed_select" not in metrics["rows"][2] and "closed_select" in metrics["rows"][1]
    driven = json.loads((out / "closed_loop" / "metrics.json").read_text())["drivers"]["ditflow@4"]["spec"]
    assert driven["run"] == str(runs["ditflow"]) and driven["kind"] == "ditflow"
    ol = json.loads((out / "open_loop" / "metrics.json").read_text())["planners"]
    assert ol["ditflow@4"]["steps"] == 4 and ol["ditflow@4"]["run"] == str(runs["ditflow"])
    assert ol["ditflow@2"]["l2_m"] != ol["ditflow@4"]["l2_m"]
    for r in metrics["rows"]:
        assert r["min_ade_m"] == ol[r["name"]]["multimodal"]["min_ade_m"] and r["K"] == 6
        assert r["l2_avg_up_to_t_avg_m"] == ol[r["name"]]["l2_m"]["avg_up_to_t"]["Avg"]
        assert r["closed_greedy"]["score"] == drivers[r["name"]]["score"]
        assert r["latency1_ms"] > 0
    tok = metrics["tokenizer"]["arbet"]
    # strings that fit are exact up to the grid; one tiny train episode learns few merges, so some are cut
    assert tok["ade_fitting_m"] <= 0.2 and tok["max_fitting_m"] <= 0.25 * 2 ** 0.5 / 2 + 1e-6
    assert tok["ade_m"] >= tok["ade_fitting_m"] and 0 < tok["fits_pct"] <= 100
    report = (out / "report.md").read_text()
    assert all(f"| {n} |" in report for n in names) and "ARBeT tokenizer round trip" in report

    # a second comparison takes the drivers already driven instead of driving them again (the expert is
    # driven again as the reference): the same aggregates, and the report says where they came from
    again = tmp_path / "again"
    common = ["--data", str(samples), "--eval-config", str(default_config_path("tiny/eval.yaml")),
              "--closed-loop-config", str(cl), "--select", "2", "--repeats", "2", "--batch-repeats", "1",
              "--no-progress"]
    pair = ["--planner", f"vqbet={runs['vqbet']}", "--planner", str(runs["bet"])]
    assert main(["eval", "compare", *pair, "--out", str(again), "--episodes", "1", "--closed-loop-from", str(out),
                 *common]) == 0
    m2 = json.loads((again / "metrics.json").read_text())
    reused = ["vqbet", "vqbet+select2", "bet", "bet+select2"]
    assert sorted(m2["settings"]["closed_loop_reused"]) == sorted(reused)
    assert all(m2["closed_loop"]["drivers"][k] == drivers[k] for k in [*reused, "expert"])
    assert json.loads((again / "closed_loop" / "metrics.json").read_text())["order"] == ["expert", *reused]


def test_compare_refuses_closed_loop_drivers_from_other_episodes_or_runs(trained, tmp_path, capsys):
    samples, runs = trained
    cl = tmp_path / "closed_loop.yaml"
    cfg = yaml.safe_load(default_config_path("tiny/closed_loop.yaml").read_text())
    cl.write_text(yaml.safe_dump({**cfg, "duration_s": 2.0}))
    common = ["--data", str(samples), "--eval-config", str(default_config_path("tiny/eval.yaml")),
              "--closed-loop-config", str(cl), "--select", "2", "--repeats", "1", "--batch-repeats", "1",
              "--limit", "8", "--no-progress"]
    first = tmp_path / "first"
    assert main(["eval", "compare", "--planner", f"bet={runs['bet']}", "--out", str(first), "--episodes", "1",
                 *common]) == 0
    capsys.readouterr()
    metrics = first / "closed_loop" / "metrics.json"
    assert main(["eval", "compare", "--planner", f"bet={runs['bet']}", "--out", str(tmp_path / "x"), "--episodes", "2",
                 "--closed-loop-from", str(first), *common]) == 2
    err = capsys.readouterr().err
    assert str(metrics) in err and "episodes is 1" in err
    # the same label, another run: refused, naming the driver
    assert main(["eval", "compare", "--planner", f"bet={runs['vqbet']}", "--out", str(tmp_path / "y"), "--episodes", "1",
                 "--closed-loop-from", str(first), *common]) == 2
    assert "driver 'bet'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
