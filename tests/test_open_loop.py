"""Open-loop evaluation end to end on hand-built samples whose every figure is known."""

import json
from pathlib import Path

import numpy as np
import pytest

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import DataError
from drivebet.planner import Plan
from drivebet.sample_writer import write_samples
from drivebet.samples import load_samples
from drivebet.scenelog import Lane, Road, SceneMeta, write_scenes_index
from eval.open_loop import EvalConfig, evaluate_open_loop, write_open_loop_report
from eval.planner_spec import parse_planner_spec
from eval.planners import ConstantVelocityPlanner

EGO_STATE = ["speed", "accel", "yaw_rate", "length", "width"]
N, T, A = 8, 12, 2
TIMES = 0.5 * np.arange(1, T + 1)


def write_eval_samples(root: Path, **change) -> Path:
    """8 samples at 20 m/s on a two-lane road (y = 0 and 4, 4 m lanes: drivable y in [-2, 6]).

    Ground truth: sample 0 moves to the left lane (y = 4), samples 4-7 drift 1 m left, the rest go
    straight; sample 2's last three waypoints are invalid (and hold garbage). Agents: a stopped car
    at x = 60 in sample 0's lane (the constant-velocity plan hits it at 3 s only), a car glued 1 m
    ahead of sample 1's ego (the logged ego collides with it too, so it is excluded). Sample 7 sits
    at y = 5 heading 0.1 rad left, so straight ahead leaves the road after 10 m.
    """
    meta = SceneMeta(scene_id="s0", source="test", dt=0.1, n_frames=1, ego_candidates=[0],
                     road=Road(lanes=[Lane(0, np.array([[-100.0, 0.0], [3000.0, 0.0]]), 4.0),
                                      Lane(1, np.array([[-100.0, 4.0], [3000.0, 4.0]]), 4.0)]))
    write_scenes_index(root / "log", [meta])
    ego_state = np.zeros((N, len(EGO_STATE)), np.float32)
    ego_state[:, 0], ego_state[:, 3], ego_state[:, 4] = 20.0, 4.0, 1.8
    target = np.zeros((N, T, 3), np.float32)
    target[..., 0] = 20.0 * TIMES
    target[0, :, 1] = 4.0
    target[4:, :, 1] = 1.0
    mask = np.ones((N, T), bool)
    mask[2, 9:] = False
    target[2, 9:] = 1e3
    boxes = np.zeros((N, A, T, 5), np.float32)
    bmask = np.zeros((N, A, T), bool)
    boxes[0, 0] = [60.0, 0.0, 0.0, 4.0, 2.0]
    boxes[1, 1] = np.stack([20.0 * TIMES + 1.0, 0 * TIMES, 0 * TIMES, 4 + 0 * TIMES, 2 + 0 * TIMES], axis=-1)
    bmask[0, 0] = bmask[1, 1] = True
    pose = np.zeros((N, 3))
    pose[:, 0] = 100.0 + 50.0 * np.arange(N)
    pose[7, 1:] = [5.0, 0.1]
    arrays = {
        "ego_history": np.zeros((N, 4, 4), np.float32), "ego_history_mask": np.ones((N, 4), bool),
        "ego_state": ego_state, "objects": np.zeros((N, 2, 3), np.float32), "objects_mask": np.zeros((N, 2), bool),
        "command": np.zeros(N, np.int64), "target": target, "target_mask": mask, "gt_boxes": boxes,
        "gt_boxes_mask": bmask, "scene_index": np.zeros(N, np.int32), "ego_id": np.arange(N, dtype=np.int32),
        "anchor_t": np.zeros(N), "anchor_pose": pose,
    }
    arrays.update(change.pop("arrays", {}))
    manifest = {"features": {"ego_state": [{"name": n, "unit": ""} for n in EGO_STATE]},
                "config": {"observation": {"future_hz": 2.0}}, "stats": {},
                "scenes": [{"scene_id": "s0", "source": "test", "log_dir": str(root / "log")}]}
    manifest.update(change)
    return write_samples(root / "samples", {"test": arrays}, manifest)


class FanPlanner(ConstantVelocityPlanner):
    """Constant velocity, sample s shifted s metres left and tagged with primary code s."""

    name = "fan"

    def plan(self, obs, num_samples=1, greedy=False, temperature=1.0, top_k=None, seed=None):
        base = super().plan(obs, num_samples).trajectories
        s = np.zeros(num_samples) if greedy else np.arange(num_samples)
        base[..., 1] += s[None, :, None]
        codes = np.zeros(base.shape[:2] + (2,), np.int64)
        codes[..., 0] = s
        return Plan(trajectories=base, codes=codes, probs=None)


@pytest.fixture
def cfg() -> EvalConfig:
    return load_config(default_config_path("tiny/eval.yaml"), EvalConfig, ["batch_size=3"])


def test_cv_planner_keeps_speed_straight_ahead():
    planner = ConstantVelocityPlanner.from_features({"ego_state": [{"name": "x"}, {"name": "speed"}]}, 4, 0.5)
    plan = planner.plan({"ego_state": np.array([[0.0, 10.0], [0.0, 22.0]], np.float32)}, num_samples=2)
    assert plan.trajectories.shape == (2, 2, 4, 3) and plan.codes is None
    np.testing.assert_allclose(plan.trajectories[0, 1, :, 0], [5.0, 10.0, 15.0, 20.0])
    np.testing.assert_allclose(plan.trajectories[1, 0, :, 0], [11.0, 22.0, 33.0, 44.0])
    assert not plan.trajectories[..., 1:].any()


def test_cv_spec_builds_the_baseline_and_finds_its_speed_column():
    assert isinstance(parse_planner_spec("cv").build(), ConstantVelocityPlanner)
    with pytest.raises(DataError, match="no 'speed' column"):
        parse_planner_spec("cv").build(features={"ego_state": [{"name": "v"}]})


def test_every_figure_of_the_cv_planner_by_hand(tmp_path, cfg):
    data = write_eval_samples(tmp_path)
    planners = {"cv": parse_planner_spec("cv").build(features={"ego_state": [{"name": n} for n in EGO_STATE]})}
    m = evaluate_open_loop(planners, data, "test", cfg, progress=False).metrics
    cv = m["planners"]["cv"]
    # L2: sample 0 is 4 m off, samples 4-7 1 m: 8 / 8 samples, 8 / 7 once sample 2 is invalid
    assert cv["l2_m"]["at_t"]["1s"] == pytest.approx(1.0)
    assert cv["l2_m"]["at_t"]["6s"] == pytest.approx(8.0 / 7.0)
    assert cv["l2_m"]["avg_up_to_t"]["6s"] == pytest.approx((9 * 1.0 + 3 * 8.0 / 7.0) / 12)
    assert cv["l2_m"]["at_t"]["Avg6"] == pytest.approx((4 * 1.0 + 2 * 8.0 / 7.0) / 6)  # 5 s and 6 s lack sample 2
    for mode in ("stp3", "centre_in_box", "exact"):
        col = cv[f"collision_{mode}_pct"]
        # one hit at 3 s (the stopped car); sample 1's hits are excluded (the logged ego collides)
        assert col["per_waypoint"] == pytest.approx([0, 0, 0, 0, 0, 12.5, 0, 0, 0, 0, 0, 0])
        assert col["at_t"]["3s"] == pytest.approx(12.5) and col["at_t"]["Avg"] == pytest.approx(12.5 / 3)
        assert col["avg_up_to_t"]["3s"] == pytest.approx(12.5 / 6)
        gt = m["ground_truth"][f"collision_{mode}_pct"]["at_t"]
        assert gt["1s"] == pytest.approx(12.5) and gt["6s"] == pytest.approx(100.0 / 7)
    assert cv["offroad_pct"]["all_waypoints"] == pytest.approx(100.0 * 11 / 93)
    assert cv["offroad_pct"]["at_t"]["1s"] == pytest.approx(12.5)
    assert m["ground_truth"]["offroad_pct"] == pytest.approx(100.0 * 12 / 93)
    mm = cv["multimodal"]
    assert mm["ade_m"] == pytest.approx(1.0) and mm["min_ade_m"] == pytest.approx(1.0)
    assert mm["min_fde_m"] == pytest.approx(8.0 / 7.0)
    assert mm["miss_rate_pct"] == pytest.approx(100.0 / 7)
    assert mm["endpoint_diversity_m"] == 0.0 and mm["primary_code_entropy_bits"] is None


def test_sampled_plans_drive_min_ade_diversity_and_code_entropy(tmp_path, cfg):
    data = write_eval_samples(tmp_path)
    m = evaluate_open_loop({"fan": FanPlanner()}, data, "test", cfg, progress=False).metrics
    mm = m["planners"]["fan"]["multimodal"]
    assert mm["ade_m"] == pytest.approx(1.0)               # greedy = constant velocity
    assert mm["min_ade_m"] == pytest.approx(2.0 / 8)       # sample 0's best plan is 2 m off
    assert mm["min_fde_m"] == pytest.approx(2.0 / 7)
    assert mm["miss_rate_pct"] == 0.0                      # 2 m is not more than 2 m
    assert mm["endpoint_diversity_m"] == pytest.approx(4.0 / 3)
    assert mm["primary_code_entropy_bits"] == pytest.approx(np.log2(3)) and mm["primary_codes_used"] == 3


def test_invalid_waypoints_are_out_of_every_figure(tmp_path, cfg):
    # sample 2's invalid waypoints get an agent on top of them and a plan far off road: nothing changes
    base = evaluate_open_loop({"cv": ConstantVelocityPlanner()}, write_eval_samples(tmp_path / "a"), "test", cfg,
                              progress=False).metrics
    arrays = load_samples(write_eval_samples(tmp_path / "b"), "test")
    arrays["gt_boxes"][2, 0, 9:] = [[100.0 + 10 * i, 0.0, 0.0, 30.0, 3.0] for i in range(3)]
    arrays["gt_boxes_mask"][2, 0, 9:] = True
    arrays["target"][2, 9:] = -5e3
    changed = evaluate_open_loop({"cv": ConstantVelocityPlanner()}, write_eval_samples(tmp_path / "c", arrays=arrays),
                                 "test", cfg, progress=False).metrics
    for key in ("l2_m", "collision_stp3_pct", "collision_centre_in_box_pct", "collision_exact_pct", "offroad_pct",
                "multimodal"):
        assert changed["planners"]["cv"][key] == base["planners"]["cv"][key], key
    assert changed["ground_truth"] == base["ground_truth"]


def test_cli_writes_metrics_report_and_plots(tmp_path, capsys):
    data = write_eval_samples(tmp_path)
    out = tmp_path / "report"
    rc = main(["eval", "open-loop", "--data", str(data), "--out", str(out), "--planner", "cv", "--no-progress",
               "--config", str(default_config_path("tiny/eval.yaml")), "--samples", "2"])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["num_samples"] == 2 and metrics["n_samples"] == N
    report = (out / "report.md").read_text()
    for text in ("L2 at t (UniAD convention)", "L2 averaged up to t (ST-P3 / VAD convention)", "Avg6",
                 "Col. ST-P3 grid 3s (%)", "Col. exact 6s (%)", "minADE_2", "Off-road",
                 "| cv | centre-in-box grid |", "GT ego, ST-P3 grid rule", "Collision, ST-P3 grid rule"):
        assert text in report, text
    assert (out / "plots" / "l2_vs_horizon.png").stat().st_size > 10_000
    assert (out / "plots" / "bev_cv.png").stat().st_size > 10_000
    assert "L2 at t (UniAD convention)" in capsys.readouterr().out


def test_report_can_hold_several_planners(tmp_path, cfg):
    result = evaluate_open_loop({"cv": ConstantVelocityPlanner(), "fan": FanPlanner()}, write_eval_samples(tmp_path),
                                "test", cfg, progress=False)
    out = write_open_loop_report(tmp_path / "r", result)
    table = (out / "report.md").read_text()
    assert "| cv |" in table and "| fan |" in table
    assert sorted(p.name for p in (out / "plots").iterdir()) == ["bev_cv.png", "bev_fan.png", "l2_vs_horizon.png"]


@pytest.mark.parametrize("change, message", [
    ({"features": {"ego_state": [{"name": n, "unit": ""} for n in EGO_STATE[:4]]}}, "'ego_state' has 5 columns"),
    ({"features": {"ego_state": [{"name": n, "unit": ""} for n in ["speed", "a", "b", "c", "d"]]}}, "no 'length'"),
    ({"config": {"observation": {"future_hz": 10.0}}}, "future_hz"),
    ({"arrays": {"gt_boxes": np.zeros((N, A, 10, 5), np.float32), "gt_boxes_mask": np.zeros((N, A, 10), bool)}},
     "'gt_boxes' has shape"),
    ({"arrays": {"scene_index": np.full(N, 3, np.int32)}}, "'scene_index'"),
])
def test_mismatched_samples_give_a_clear_error_and_no_report(tmp_path, capsys, change, message):
    data = write_eval_samples(tmp_path, **change)
    with pytest.raises(DataError, match=message):
        evaluate_open_loop({"cv": ConstantVelocityPlanner()}, data, "test", EvalConfig(), progress=False)
    out = tmp_path / "report"
    assert main(["eval", "open-loop", "--data", str(data), "--out", str(out), "--planner", "cv", "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_truncated_samples_file_is_a_clear_error(tmp_path, capsys):
    data = write_eval_samples(tmp_path)
    f = data / "test" / "gt_table.npy"  # the stored GT boxes (drivebet.samples, format 2)
    f.write_bytes(f.read_bytes()[:200])
    assert main(["eval", "open-loop", "--data", str(data), "--out", str(tmp_path / "r"), "--planner", "cv"]) == 2
    err = capsys.readouterr().err
    assert "gt_table.npy" in err and "truncated" in err
    assert not (tmp_path / "r").exists()


def test_same_inputs_give_the_same_metrics_and_report_bytes(tmp_path, cfg):
    data = write_eval_samples(tmp_path)
    outs = [write_open_loop_report(tmp_path / f"r{i}", evaluate_open_loop({"fan": FanPlanner()}, data, "test", cfg,
                                                                        progress=False)) for i in range(2)]
    for name in ("metrics.json", "report.md"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()
