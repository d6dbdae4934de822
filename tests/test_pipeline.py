"""``drivebet pipeline``: a YAML of drivebet commands run in order, each once; reruns skip what is done, a changed
command is refused, a failure stops with the stage named, a seed group's training resumes; and the shipped issue-27
pipeline file expands into the commands its results docs ran."""

import json
import shlex

import pytest

from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import ConfigError
from eval.demo.runner import _command
from eval.demo.stages import Stage
from eval.pipeline import expand_globs, load_pipeline

TINY = default_config_path("tiny")

PIPELINE = f"""
description: two recordings, one build over both (a glob), an MLP seed group and its fine-tune from the group
vars:
  episodes: 2
  steps: --set train.steps=6 --set train.checkpoint_every=3 --set train.val_every=3
lists:
  sources:
    - {{part: a, seed: 20}}
    - {{part: b, seed: 30}}
stages:
  - name: record ${{part}}
    each: sources
    run: data record-highway --config tiny/highway.yaml --episodes ${{episodes}} --seed ${{seed+1}} --out ${{out}}/logs/${{part}}
  - name: build
    run: >-
      data build --config tiny/samples.yaml --set 'splits={{train: 0.5, val: 0.5, test: 0.0}}' --logs glob:${{out}}/logs/*
      --out ${{out}}/samples --no-progress
  - name: train
    run: train --config {TINY / 'mlp.yaml'} --data ${{out}}/samples --out ${{out}}/runs/base --seeds 0 1 ${{steps}}
  - name: fine-tune
    run: train --config {TINY / 'mlp.yaml'} --data ${{out}}/samples --out ${{out}}/runs/ft --seeds 0 1 --init ${{out}}/runs/base ${{steps}}
"""


def _write(tmp_path, text=PIPELINE, name="p.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_pipeline_runs_every_stage_once_and_a_rerun_skips_them(tmp_path, capsys):
    path, out = _write(tmp_path), tmp_path / "out"
    assert main(["pipeline", str(path), "--out", str(out)]) == 0
    first = capsys.readouterr().out
    # the glob took both recordings, in sorted order; ${seed+1} is the list's seed plus one
    scenes = {p.name: json.loads((out / "logs" / p.name / "scenes.json").read_text()) for p in (out / "logs").iterdir()}
    assert sorted(scenes) == ["a", "b"]
    build = json.loads((out / "pipeline" / "stages" / "build.json").read_text())
    logs = build["command"][build["command"].index("--logs") + 1:build["command"].index("--out")]
    assert logs == [str(out / "logs" / "a"), str(out / "logs" / "b")]
    record_a = json.loads((out / "pipeline" / "stages" / "record_a.json").read_text())["command"]
    assert record_a[record_a.index("--seed") + 1] == "21"
    assert record_a[record_a.index("--config") + 1] == str(TINY / "highway.yaml")     # a config name, resolved
    # the fine-tune started each seed from the group's run of that seed
    for s in (0, 1):
        cfg = json.loads((out / "runs" / "ft" / f"seed-{s}" / "config.json").read_text())["run"]["train"]
        assert cfg["init"] == str(out / "runs" / "base" / f"seed-{s}")
    assert json.loads((out / "runs" / "ft" / "seeds.json").read_text())["seeds"] == [0, 1]
    assert "[pipeline] 5 stage(s) run; 5 of 5 done" in first
    times = json.loads((out / "stages.json").read_text())["added_s"]
    assert set(times) == {"record a", "record b", "build", "train", "fine-tune"} and min(times.values()) > 0

    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and "pipeline" not in p.parts}
    assert main(["pipeline", str(path), "--out", str(out)]) == 0
    again = capsys.readouterr().out
    assert again.count("done already, skipped") == 5 and "[pipeline] 0 stage(s) run; 5 of 5 done" in again
    assert mtimes == {p: p.stat().st_mtime_ns for p in mtimes}                    # nothing rewritten

    # a stage whose command changed since it ran is refused, naming the stage and its record
    assert main(["pipeline", str(path), "--out", str(out), "--var", "episodes=3", "--list"]) == 0
    listing = capsys.readouterr().out
    assert "| 3 | build | done |" in listing and "--episodes 3" in listing
    assert "| 1 | record a | done with another command |" in listing
    assert main(["pipeline", str(path), "--out", str(out), "--var", "episodes=3"]) == 2
    err = capsys.readouterr().err
    assert "stage 'record a' was done with another command" in err and "record_a.json" in err


def test_a_failing_stage_stops_the_pipeline_naming_it_and_leaves_no_record(tmp_path, capsys):
    text = PIPELINE.replace("--logs glob:${out}/logs/*", "--logs ${out}/logs/a ${out}/logs/missing")
    out = tmp_path / "out"
    assert main(["pipeline", str(_write(tmp_path, text)), "--out", str(out), "--until", "build"]) == 2
    err = capsys.readouterr().err
    assert "pipeline stage `build` (drivebet data build) failed" in err
    records = sorted(p.name for p in (out / "pipeline" / "stages").iterdir())
    assert records == ["record_a.json", "record_b.json"]                          # the build left none
    assert not (out / "samples").exists() and not (out / "runs").exists()        # --until stopped there


def test_an_interrupted_seed_group_resumes_and_one_without_a_checkpoint_starts_afresh(tmp_path):
    stage = Stage("train", ["train", "--out", str(tmp_path / "g"), "--seeds", "0", "1"], tmp_path / "g",
                  "train_done.json", resume=["train", "--out", str(tmp_path / "g"), "--seeds", "0", "1", "--resume"])
    (tmp_path / "g" / "seed-0").mkdir(parents=True)
    assert _command(stage) == stage.command and not (tmp_path / "g").exists()    # nothing to keep: removed
    (tmp_path / "g" / "seed-0" / "checkpoint").mkdir(parents=True)
    assert _command(stage) == stage.resume


@pytest.mark.parametrize("change,message", [
    (("  - name: build\n", "  - name: build\n    retry: 2\n"), "unknown config key stages[1].retry"),
    (("--episodes ${episodes}", "--episodes ${laps}"), "stages[0] (each[0]).run: unknown variable ${laps}"),
    (("--seed ${seed+1}", "--seed ${part+1}"), "${part+1} needs an integer, part is 'a'"),
    (("--out ${out}/samples", "--out /elsewhere/samples"), "writes --out /elsewhere/samples, outside"),
    (("--out ${out}/samples --no-progress", "--no-progress"), "stages[1].run has no --out folder"),
    (("each: sources\n", "each: others\n"), "stages[0].each names list 'others'"),
    (("  - name: fine-tune\n", "  - name: train\n"), "two stages are named 'train'"),
    (("--out ${out}/runs/ft", "--out ${out}/runs/base"), "stages 'train' and 'fine-tune' both write"),
    (("  - name: fine-tune\n", "  - name: 'train:'\n"), "stages 'train' and 'train:' differ only in punctuation"),
])
def test_a_bad_pipeline_file_is_a_config_error_naming_file_and_field(tmp_path, capsys, change, message):
    path = _write(tmp_path, PIPELINE.replace(*change))
    assert main(["pipeline", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err or "stage" in err
    assert message in err
    assert not (tmp_path / "out").exists()


def test_a_corrupt_stage_record_is_a_data_error_naming_it(tmp_path, capsys):
    path, out = _write(tmp_path), tmp_path / "out"
    record = out / "pipeline" / "stages" / "record_a.json"
    record.parent.mkdir(parents=True)
    record.write_text('{"stage": "record a", "pipeline_comm')
    assert main(["pipeline", str(path), "--out", str(out)]) == 2
    assert f"{record}: unreadable JSON" in capsys.readouterr().err
    assert not (out / "logs").exists()                                         # refused before anything ran


def test_a_glob_that_matches_nothing_names_the_stage(tmp_path):
    stages = load_pipeline(_write(tmp_path), tmp_path / "out")
    with pytest.raises(ConfigError, match=r"stage 'build': glob:.*/logs/\* matches no path"):
        expand_globs(stages[2])


def test_the_planner_pipeline_runs_the_commands_of_issue_27s_rounds(tmp_path):
    """configs/pipelines/planner.yaml against the commands docs/results/2026-12-24-*.md give: the round seeds, the
    labellers, the fine-tunes' starting runs and pool weights."""
    out = tmp_path / "pl"
    stages = {s.name: s for s in load_pipeline(default_config_path("pipelines/planner.yaml"), out)}
    assert len(stages) == 87

    def cmd(name):
        return shlex.join(stages[name].text)

    assert cmd("round 1: DAgger lane-drop, seed 0") == (
        f"data dagger --planner vq+route={out}/runs/base/seed-0 --scenario lane-drop --episodes 60 --seed 14000 "
        f"--anticipate-s 1.5 --workers 2 --set 'expert.discretionary_rate=[0.0, 0.0]' --set route.beside_end=free "
        f"--out {out}/dagger/r1/s0/lane-drop")
    assert "--episodes 30 --seed 15400" in cmd("round 1: DAgger cut-in, seed 1")
    assert "--keep-lane --episodes 30 --seed 17200" in cmd("round 2: DAgger stopped-car (keep-lane), seed 2")
    assert "--seed 18180" in cmd("round 3: DAgger stopped-approach told keep, seed 1")
    assert "--set route.otherwise=keep" in cmd("round 3: DAgger stopped-approach told keep, seed 1")
    assert "round 3: DAgger highway-v0 with wishes, seed 1" not in stages                  # seed 0 only
    drawn = cmd("round 4: DAgger dense with drawn commands, seed 2")
    assert "--seed 19270" in drawn and "--set route.draw_rate=0.15" in drawn and "runs/r3/seed-2" in drawn
    fast = stages["round 4: DAgger stopped-fast told keep, seed 0"].argv
    assert fast[fast.index("--scenario") + 1] == str(default_config_path("dagger/stopped-fast.yaml"))
    late = cmd("round 5: DAgger alongside-late, seed 1")
    assert "runs/r4/seed-1" in late and "--seed 21600" in late and "--set route.draw_rate=1.0" in late
    for r, init, repeat in (("1", "base", 20), ("2", "r1", 20), ("3", "r1", 20), ("4", "r1", 10), ("5", "r1", 10)):
        ft = cmd(f"round {r}: fine-tune (3 seeds)")
        assert f"--init {out}/runs/{init} " in ft and f"train.repeat={{dagger: {repeat}}}" in ft, ft
        assert ("train.repeat_refused=10" in ft) == (r != "1")
        assert ("train.blocked_told=1.0" in ft) == (r in "45")              # session 22: the last two rounds
        build = stages[f"round {r}: build"].text
        assert build[build.index("--out") + 1] == f"{out}/samples/r{r}"
        assert f"glob:{out}/dagger/r[{''.join(str(i) for i in range(1, int(r) + 1))}]/*/*" in build
