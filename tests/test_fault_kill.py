"""Kills: a rerun completes with the uninterrupted run's output, nothing half-written reads as complete,
killed writers' temporaries are cleared, and --resume before the first checkpoint starts from step 0.

The full drill (>= 10 seeded kill -9 moments for each of record-sumo, record-highway, build, train and
closed loop) is ``python scripts/fault_drills.py --work DIR``; here a few moments of the cheapest."""

import importlib.util
import subprocess
import sys

import pytest
from test_train_resume import _kill_at

from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.io import atomic_path, make_temp_dir, remove_stale

SCRIPT = default_config_path("").parent / "scripts" / "fault_drills.py"
TINY = default_config_path("tiny")


def _drills():
    spec = importlib.util.spec_from_file_location("fault_drills", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fault_drills"] = module          # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_build_killed_at_seeded_moments_reruns_to_the_same_bytes(known_log, tmp_path):
    drills = _drills()
    d = drills.Drill("build", ["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", str(known_log),
                               "--out", "{out}", "--no-progress"], "samples")
    counts = drills.drill(d, tmp_path, moments=2, seed=0)
    assert counts["moments"] == 2 and counts["killed"] >= 1
    assert counts["rerun_ok"] == 2 and counts["accepted_half_written"] == 0 and counts["stale"] == 0


def test_a_kill_moment_past_the_end_of_a_faster_run_is_retried_at_that_runs_own_length(tmp_path):
    # the reference took 20 s (a loaded machine); this run takes ~1 s: the kill at half of 20 s comes too late,
    # so the drill measures the run and kills the next one at half of its own length
    drills = _drills()
    marker = tmp_path / "out"
    argv = [sys.executable, "-c", f"import time, pathlib; pathlib.Path({str(marker)!r}).mkdir(); time.sleep(1.0)"]
    killed, seconds = drills.kill_at_fraction(argv, marker, 0.5, 20.0)
    assert killed and 0.9 < seconds < 10.0
    assert not drills.kill_at_fraction(argv, marker, 0.5, 20.0, tries=1)[0]     # one try: too late, as before


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_temporaries_of_killed_writers_are_removed_and_live_ones_kept(tmp_path):
    dead = _dead_pid()
    for name in (f".out.tmp-{dead}", f".out.old-{dead}", f".out.scratch-{dead}-x1", ".out.tmp-1",
                 f".out.notes-{dead}", f".outer.tmp-{dead}", f".out.b.tmp-{dead}"):
        (tmp_path / name).mkdir()
    remove_stale(tmp_path, ".out.")
    # pid 1 is alive; other kinds and other targets' copies are not ours to remove
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".out.b.tmp-{dead}", f".out.notes-{dead}",
                                                          ".out.tmp-1", f".outer.tmp-{dead}"]
    with atomic_path(tmp_path / "out.b") as tmp:   # a writer clears its own target's stale copies
        tmp.write_text("x")
    scratch = make_temp_dir(tmp_path, prefix=".outer.scratch-")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f".out.notes-{dead}", ".out.tmp-1", "out.b",
                                                                 scratch.name])


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    from eval.bench.model import synthetic_samples
    return synthetic_samples(tmp_path_factory.mktemp("samples"), 200, 32, seed=1)


ARGS = ["--set", "train.steps=30", "--set", "train.checkpoint_every=20", "--set", "train.val_every=10"]


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_from_step_0(samples, tmp_path, monkeypatch,
                                                                              capsys):
    cfg = ["--config", str(TINY / "mlp.yaml"), "--data", str(samples)]
    assert main(["train", *cfg, "--out", str(tmp_path / "full"), *ARGS]) == 0
    with monkeypatch.context() as m:
        _kill_at(m, 15)                 # after a validation (step 10), before the first checkpoint (step 20)
        assert main(["train", *cfg, "--out", str(tmp_path / "killed"), *ARGS]) == 130   # "interrupted"
    assert not (tmp_path / "killed" / "checkpoint").exists() and (tmp_path / "killed" / "log.jsonl").is_file()
    capsys.readouterr()
    # no --config: the run's own config.json (written at its start) says what to train
    assert main(["train", "--data", str(samples), "--out", str(tmp_path / "killed"), "--resume"]) == 0
    assert "no checkpoint to resume from (the run stopped before its first one); training starts from step 0" \
        in capsys.readouterr().out
    full, resumed = tmp_path / "full", tmp_path / "killed"
    assert (resumed / "log.jsonl").read_text() == (full / "log.jsonl").read_text()
    assert (resumed / "model.safetensors").read_bytes() == (full / "model.safetensors").read_bytes()


def test_resume_of_a_run_that_never_started_trains_it_from_step_0(samples, tmp_path, capsys):
    out = tmp_path / "new"
    assert main(["train", "--config", str(TINY / "mlp.yaml"), "--data", str(samples), "--out", str(out), "--resume",
                 *ARGS]) == 0
    assert "training starts from step 0" in capsys.readouterr().out
    assert (out / "checkpoint" / "training_state.pt").is_file()
