"""Seed groups: ``drivebet train --seeds`` (one run per seed, resumable), ``--planner NAME=GROUP`` (one spec per
run, labelled NAME#S) and the reports' spread rows and ``seed_groups`` figures (``eval.seeds``)."""

import json
import re
import shutil

import pytest

import drivebet.train.loop as train_module
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import ConfigError, DataError
from drivebet.seed_group import write_seed_group
from eval.planner_spec import parse_planner_spec, parse_planner_specs
from eval.seeds import group_figures, seed_groups, spread_cell, with_seed_rows

TINY = default_config_path("tiny")
STEPS = ["--set", "train.steps=12", "--set", "train.checkpoint_every=6", "--set", "train.val_every=6"]
SAME_BYTES = ("model.safetensors", "config.json", "stats.json", "checkpoint/model.safetensors")


def _train(samples, out, *extra):
    return main(["train", "--config", str(TINY / "mlp.yaml"), "--data", str(samples), "--out", str(out),
                 *STEPS, *extra])


@pytest.fixture(scope="module")
def trained(pipeline, tmp_path_factory):
    """group/ (seeds 0 and 1, the tiny MLP for 12 steps) and plain/ (the same with --set train.seed=1)."""
    root = tmp_path_factory.mktemp("seeds")
    assert _train(pipeline / "samples", root / "group", "--seeds", "0", "1") == 0
    assert _train(pipeline / "samples", root / "plain", "--set", "train.seed=1") == 0
    return root


def test_seeds_train_one_run_per_seed_each_byte_equal_to_a_plain_seeded_run(trained):
    group = trained / "group"
    assert json.loads((group / "seeds.json").read_text()) == {
        "format": "drivebet-seed-group", "version": 1, "seeds": [0, 1], "runs": ["seed-0", "seed-1"]}
    assert json.loads((group / "seed-0" / "config.json").read_text())["run"]["train"]["seed"] == 0
    assert (group / "seed-0" / "model.safetensors").read_bytes() != (group / "seed-1" / "model.safetensors").read_bytes()
    for name in SAME_BYTES:
        assert (group / "seed-1" / name).read_bytes() == (trained / "plain" / name).read_bytes(), name
    best = [json.loads((f / "best.json").read_text()) for f in (group / "seed-1", trained / "plain")]
    assert [{k: v for k, v in b.items() if k != "wall_s"} for b in best][0] == \
        {k: v for k, v in best[1].items() if k != "wall_s"}


def test_resume_skips_a_finished_seed_and_continues_an_interrupted_one(pipeline, trained, tmp_path, monkeypatch,
                                                                       capsys):
    real, calls = train_module._write_record, []

    def write(log, record):                 # die (as a SIGINT) in the second run, after its checkpoint at 6
        if record["step"] == 9 and "split" not in record:
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt
        real(log, record)

    with monkeypatch.context() as m:
        m.setattr(train_module, "_write_record", write)
        assert _train(pipeline / "samples", tmp_path / "g", "--seeds", "0", "1") == 130
    assert not (tmp_path / "g" / "seeds.json").exists()       # the group is not complete
    first = (tmp_path / "g" / "seed-0" / "model.safetensors").stat().st_mtime_ns
    capsys.readouterr()

    assert main(["train", "--data", str(pipeline / "samples"), "--out", str(tmp_path / "g"), "--seeds", "0", "1",
                 "--resume"]) == 0
    out = capsys.readouterr().out
    assert f"seed 0 (1/2): {tmp_path / 'g' / 'seed-0'} is finished, skipped" in out
    assert f"seed 1 (2/2): training {tmp_path / 'g' / 'seed-1'}" in out
    assert (tmp_path / "g" / "seed-0" / "model.safetensors").stat().st_mtime_ns == first
    for name in SAME_BYTES:
        assert (tmp_path / "g" / "seed-1" / name).read_bytes() == (trained / "group" / "seed-1" / name).read_bytes()
    assert json.loads((tmp_path / "g" / "seeds.json").read_text())["seeds"] == [0, 1]


def test_init_from_a_seed_group_starts_each_seed_from_its_own_run(pipeline, trained, tmp_path, capsys):
    """``--seeds 0 1 --init GROUP`` (a DAgger round's fine-tune of a whole group): seed S starts from GROUP/seed-S,
    byte for byte the run ``--init GROUP/seed-S --set train.seed=S`` trains; a seed the group lacks is refused."""
    group = trained / "group"
    assert _train(pipeline / "samples", tmp_path / "ft", "--seeds", "0", "1", "--init", str(group)) == 0
    assert _train(pipeline / "samples", tmp_path / "one", "--init", str(group / "seed-1"),
                  "--set", "train.seed=1") == 0
    for s in (0, 1):
        cfg = json.loads((tmp_path / "ft" / f"seed-{s}" / "config.json").read_text())["run"]["train"]
        assert cfg["init"] == str(group / f"seed-{s}")
    for name in ("model.safetensors", "stats.json"):
        assert (tmp_path / "ft" / "seed-1" / name).read_bytes() == (tmp_path / "one" / name).read_bytes(), name
    assert (tmp_path / "ft" / "seed-1" / "model.safetensors").read_bytes() != \
        (group / "seed-1" / "model.safetensors").read_bytes()              # it trained on from there
    capsys.readouterr()
    assert _train(pipeline / "samples", tmp_path / "bad", "--seeds", "0", "2", "--init", str(group)) == 2
    assert f"--init {group}: the seed group holds seeds [0, 1], not seed 2" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("extra,message", [
    (["--seeds", "0", "1", "0"], "--seeds: seed 0 is given twice"),
    (["--seeds", "0", "1", "--set", "train.seed=3"], "--set train.seed=3 fixes the seed of every run"),
])
def test_bad_seeds_are_a_config_error_before_anything_is_written(pipeline, tmp_path, capsys, extra, message):
    assert _train(pipeline / "samples", tmp_path / "g", *extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_seeds_refuse_a_non_empty_folder_without_resume_and_other_seeds_with_it(pipeline, trained, tmp_path,
                                                                               capsys, monkeypatch):
    shutil.copytree(trained / "group", tmp_path / "g")
    assert _train(pipeline / "samples", tmp_path / "g", "--seeds", "0", "1") == 2
    assert "seed group folder exists and is not empty (pass --resume" in capsys.readouterr().err
    assert _train(pipeline / "samples", tmp_path / "g", "--seeds", "0", "2", "--resume") == 2
    assert "--seeds: [0, 2] but" in capsys.readouterr().err
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    assert _train(pipeline / "samples", tmp_path / "h", "--seeds", "0") == 2
    assert "--seeds: under torchrun" in capsys.readouterr().err


@pytest.fixture()
def group(pipeline, tmp_path):
    """vq/: a seed group of seeds 3 and 5, each a copy of the tiny pipeline run."""
    for s in (3, 5):
        shutil.copytree(pipeline / "run", tmp_path / "vq" / f"seed-{s}")
    write_seed_group(tmp_path / "vq", [3, 5])
    return tmp_path / "vq"


def test_a_group_expands_into_one_labelled_spec_per_run(group):
    specs = parse_planner_specs([f"fast+route={group}", "cv"], select=True)
    assert [s.label for s in specs] == ["fast+route#3", "fast+route#5", "cv"]
    assert [s.run for s in specs[:2]] == [str(group / "seed-3"), str(group / "seed-5")]
    assert [(s.kind, s.route, s.seed) for s in specs[:2]] == [("mlp", True, 3), ("mlp", True, 5)]
    assert [s.label for s in parse_planner_specs([str(group)])] == ["vq#3", "vq#5"]
    assert seed_groups([s.label for s in specs]) == {"fast+route": ["fast+route#3", "fast+route#5"]}
    with pytest.raises(ConfigError, match="is a seed group"):
        parse_planner_spec(str(group))                      # a one-planner command (data dagger)
    with pytest.raises(ConfigError, match="label 'vq#3' is given twice"):
        parse_planner_specs([str(group), f"vq={group}"])


@pytest.mark.parametrize("change,message", [
    ({"format": "other"}, "field 'format' is 'other'"),
    ({"seeds": [3, 3]}, "field 'seeds' lists a seed twice"),
    ({"seeds": [3, -1]}, "field 'seeds' is [3, -1]"),
    ({"runs": ["seed-3"]}, "field 'runs' is ['seed-3'], expected 2 folder names"),
    ({"runs": ["seed-3", "seed-9"]}, "field 'runs' names 'seed-9' (seed 5), which is no folder"),
])
def test_a_bad_seeds_json_is_a_data_error_naming_file_and_field(group, change, message):
    path = group / "seeds.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **change}))
    with pytest.raises(DataError, match=re.escape(f"{path}: {message}")):
        parse_planner_specs([f"vq={group}"])


def test_spread_of_hand_made_figures():
    assert spread_cell(["0.50", "0.80", "1.10"]) == "0.80 [0.50, 1.10]"
    assert spread_cell(["12.5% [5.1, 27.4]", "7.5% [2.0, 20.0]"]) == "10.0% [7.5, 12.5]"   # Wilson interval dropped
    assert spread_cell(["2 (1.0% of replans)", "3 (2.0% of replans)"]) == "2.5 [2, 3] (1.5% [1.0, 2.0] of replans)"
    assert spread_cell(["ST-P3 grid", "ST-P3 grid"]) == "ST-P3 grid"
    assert spread_cell(["n/a", "0.50"]) == "n/a (differs by seed)"
    entries = {"vq#0": {"l2": {"1s": 1.0, "2s": 2.0}, "kind": "vqbet", "episodes": [1.0], "ok": True},
               "vq#1": {"l2": {"1s": 2.0, "2s": 3.0}}, "vq#2": {"l2": {"1s": 6.0, "2s": None}}, "cv": {"l2": {"1s": 9.0}}}
    assert group_figures(entries, seed_groups(entries)) == {
        "vq": {"labels": ["vq#0", "vq#1", "vq#2"], "l2.1s": {"mean": 3.0, "min": 1.0, "max": 6.0}}}
    table = "| planner | L2 (m) |\n|---|---|\n| vq#0 | 1.00 |\n| cv | 9.00 |\n| vq#1 | 2.00 |\n| vq#2 | 6.00 |\n\nend"
    assert with_seed_rows(table, ["vq#0", "cv", "vq#1", "vq#2"]).split("\n")[6:] == [
        "| vq (3 seeds) | 3.00 [1.00, 6.00] |", "",
        "Rows `NAME (N seeds)`: each figure is the mean [min, max] over the seed runs' rows `NAME#S` as printed "
        "above (a printed interval is replaced by that range).", "", "end"]
    assert with_seed_rows(table, ["vq", "cv"]) == table


def test_open_loop_on_a_group_prints_and_records_the_spread(pipeline, trained, tmp_path, capsys):
    assert main(["eval", "open-loop", "--config", str(TINY / "eval.yaml"), "--data", str(pipeline / "samples"),
                 "--samples", "2", "--limit", "16", "--planner", f"mlp={trained / 'group'}", "--planner", "cv",
                 "--out", str(tmp_path / "ol"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    rows = {}
    for line in out.split("\n"):                                   # each label's row of the first table
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0][2:], line.split(" | "))
    l2_3s = [float(rows[f"mlp#{s}"][3]) for s in (0, 1)]           # the first table's "L2 3s (m)" column
    want = f"{sum(l2_3s) / 2:.2f} [{min(l2_3s):.2f}, {max(l2_3s):.2f}]"
    assert rows["mlp (2 seeds)"][3] == want
    metrics = json.loads((tmp_path / "ol" / "metrics.json").read_text())
    fig = metrics["seed_groups"]["mlp"]
    assert fig["labels"] == ["mlp#0", "mlp#1"]
    per_run = [metrics["planners"][f"mlp#{s}"]["l2_m"]["at_t"]["3s"] for s in (0, 1)]
    assert fig["l2_m.at_t.3s"] == {"mean": sum(per_run) / 2, "min": min(per_run), "max": max(per_run)}
    assert "| mlp (2 seeds) |" in (tmp_path / "ol" / "report.md").read_text()


def test_closed_loop_on_a_group_adds_the_spread_row_to_each_table(group, tmp_path, capsys):
    assert main(["eval", "closed-loop", "--planner", f"mlp={group}", "--planner", "cv", "--episodes", "1",
                 "--config", str(TINY / "closed_loop.yaml"), "--out", str(tmp_path / "cl")]) == 0
    report = (tmp_path / "cl" / "report.md").read_text()
    rows = [line for line in report.split("\n") if line.startswith("| mlp (2 seeds) |")]
    assert len(rows) == 2                                   # the driver table and the timing table
    runs = [line for line in report.split("\n") if line.startswith("| mlp#")][:2]
    speed = [float(r.split(" | ")[3]) for r in runs]       # mean speed (m/s): the two runs are the same run
    assert rows[0].split(" | ")[3] == f"{speed[0]:.2f} [{speed[0]:.2f}, {speed[1]:.2f}]"
    metrics = json.loads((tmp_path / "cl" / "metrics.json").read_text())
    fig = metrics["seed_groups"]["mlp"]
    assert fig["labels"] == ["mlp#3", "mlp#5"]
    a = metrics["drivers"]["mlp#3"]["aggregate"]["mean_speed"]
    assert fig["aggregate.mean_speed"] == {"mean": a, "min": a, "max": a}
