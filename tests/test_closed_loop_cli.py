"""``drivebet eval closed-loop`` end to end on the tiny config, and its bad-input errors."""

import json

from drivebet.cli import main
from drivebet.config import default_config_path
from eval.closed_loop.cli import driver_specs
from eval.closed_loop.evaluate import DriverSpec

TINY = str(default_config_path("tiny/closed_loop.yaml"))


def test_cli_writes_metrics_report_plots_and_video(tmp_path, capsys):
    out = tmp_path / "report"
    rc = main(["eval", "closed-loop", "--planner", "cv", "--episodes", "2", "--seed", "4", "--config", TINY,
               "--set", "duration_s=3.0", "--out", str(out), "--video", "--set", "video.every=3"])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["episodes.png", "metrics.json", "report.md", "summary.png", "video_cv.gif"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["format"] == "drivebet-closed-loop" and metrics["reference"] == "expert"
    assert metrics["order"] == ["expert", "cv"]  # the expert is driven as the score's reference
    assert sorted(metrics["drivers"]) == ["cv", "expert"]
    cv = metrics["drivers"]["cv"]
    assert [m["episode"] for m in cv["episodes"]] == [0, 1]
    assert all(m["duration_s"] == 3.0 and m["steps"] == 30 for m in cv["episodes"] if not m["collided"])
    assert 0.0 <= cv["aggregate"]["score"] <= 1.0
    assert cv["aggregate"]["mean_speed"] > 20.0
    assert "| cv |" in (out / "report.md").read_text()
    assert not list(tmp_path.glob(".report*"))  # no temporary folder left behind


def test_cli_rejects_a_kind_for_a_run_and_select_on_a_reference(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["eval", "closed-loop", "--planner", "vqbet", "--config", TINY, "--out", str(out)]) == 2
    assert "--planner 'vqbet': vqbet is neither a run folder nor one of ['cv', 'expert', 'expert-tracked']" in capsys.readouterr().err
    assert main(["eval", "closed-loop", "--planner", "cv+select4=cv", "--config", TINY, "--out", str(out)]) == 2
    assert "--planner 'cv+select4=cv': +select4 needs a planner that samples" in capsys.readouterr().err
    assert main(["eval", "closed-loop", "--config", TINY, "--set", "replan_hz=3", "--out", str(out)]) == 2
    assert "replan_hz" in capsys.readouterr().err
    assert main(["eval", "closed-loop", "--config", TINY, "--set", "env.common.lanes_cnt=2", "--out", str(out)]) == 2
    assert "lanes_cnt" in capsys.readouterr().err
    assert not out.exists()


def test_reference_drivers_are_not_driven_twice_when_samples_are_given():
    specs = driver_specs(["expert", "cv"], "some/samples")
    assert specs == [DriverSpec("expert"), DriverSpec("cv")]
    assert driver_specs(None, "some/samples") == specs   # the default drivers
