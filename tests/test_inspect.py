from drivebet.cli import main
from drivebet.config import default_config_path

PNG = b"\x89PNG\r\n\x1a\n"


def test_inspect_scene_log_counts_lane_changes_and_plots(known_log, tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert main(["data", "inspect", str(known_log), "--plot", str(out), "--frame", "120"]) == 0
    text = capsys.readouterr().out
    assert "4 scenes (synthetic 4)" in text and "24 agents" in text
    # each known scene: the ego changes left once, the truck right once
    assert "lane changes (all agents):      left 4   right 4" in text
    assert "p50 25.0" in text
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 10_000


def test_inspect_samples_shows_splits_commands_ranges_and_plots(known_log, tmp_path, capsys):
    samples = tmp_path / "samples"
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--logs",
                 str(known_log), "--out", str(samples), "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "sample.png"
    assert main(["data", "inspect", str(samples), "--plot", str(out), "--index", "16"]) == 0
    text = capsys.readouterr().out
    for split in ("train", "val", "test"):
        assert f"  {split:<5}" in text
    assert "left 12  right 12" in text
    line = next(ln for ln in text.splitlines() if ln.startswith("ego_state.n_lanes"))
    assert line.split()[1:] == ["3.000", "3.000", "3.000"]
    assert out.read_bytes()[:8] == PNG and out.stat().st_size > 10_000


def test_inspect_unknown_folder_fails(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path)]) == 2
    assert "neither a scene-log folder" in capsys.readouterr().err
