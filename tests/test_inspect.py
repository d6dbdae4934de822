import numpy as np
from synthetic import AgentSpec, scene_from_specs, write_log

from data_tools.coverage import coverage, sample_coverage
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.samples import load_samples, read_manifest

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


def test_coverage_of_the_known_scene(known_log, tmp_path, capsys):
    samples = tmp_path / "samples"
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--logs",
                 str(known_log), "--out", str(samples), "--no-progress"]) == 0
    c = coverage(samples)
    n = c["samples"]
    # everybody drives 25 m/s but agent 3 (24 m/s): the two speed bins around 25 m/s hold every sample
    assert c["speed"][[9, 10]].sum() == n and c["speed"][10] > 0 and c["speed"][9] > 0
    assert c["lanes"] == {3: n}
    assert c["leader ttc"].sum() == 0 and c["flags"]["leader ttc < 3 s"] == 0   # no leader is ever slower
    assert c["no leader"] + c["leader not closing"] == n
    assert c["flags"]["stopped object in view"] == 0 and 0 < c["flags"]["truck in view"] < n
    assert c["scenes"] == {"synthetic": n}
    out = tmp_path / "coverage.png"
    capsys.readouterr()
    assert main(["data", "inspect", str(samples), "--coverage", str(out)]) == 0
    assert "lanes: 3 100.0 %" in capsys.readouterr().out
    assert out.read_bytes()[:8] == PNG and not list(tmp_path.glob("*.tmp.png"))


def test_coverage_sees_a_closing_leader_and_a_stopped_car(tmp_path):
    # ego 25 m/s in lane 0; its leader 60 m ahead at 20 m/s (bumper gap 55.5 m, closing 5 m/s); a car stands
    # in lane 1 120 m ahead (in view once the ego is within 100 m of it)
    specs = [AgentSpec(lane=0, x0=50.0, speed=25.0), AgentSpec(lane=0, x0=110.0, speed=20.0),
             AgentSpec(lane=1, x0=170.0, speed=0.0)]
    logs = write_log(tmp_path / "logs", [scene_from_specs(f"closing-{i}", specs, 100) for i in range(3)])
    samples = tmp_path / "samples"
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--logs",
                 str(logs), "--out", str(samples), "--no-progress"]) == 0
    manifest = read_manifest(samples)
    keys = ("ego_state", "objects", "objects_mask", "scene_index", "neighbours", "neighbours_mask", "ego_id",
            "anchor_t")
    a = {k: np.asarray(v) for k, v in load_samples(samples, "train", keys=keys, mmap=True).items()}
    per = sample_coverage(a, manifest)
    ego = a["ego_id"] == 0
    assert ego.any()
    np.testing.assert_allclose(per["leader gap"][ego], 55.5 - 5.0 * a["anchor_t"][ego], atol=0.05)
    np.testing.assert_allclose(per["leader ttc"][ego], (55.5 - 5.0 * a["anchor_t"][ego]) / 5.0, atol=0.01)
    sees = 170.0 - (50.0 + 25.0 * a["anchor_t"][ego]) < 100.0
    assert (per["stopped object in view"][ego] == sees).all() and sees.any() and not sees.all()
    assert not per["stopped object in view"][a["ego_id"] == 2].any()   # the stopped car itself sees none
