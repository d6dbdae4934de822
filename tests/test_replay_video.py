"""``drivebet eval replay --video``: top-down GIFs of replay episodes (ego, its crash partner, reactive agents),
the episodes they show, figures unchanged by them, bad input refused."""

import json

import imageio.v3 as iio
import numpy as np
import pytest
from test_replay import EGO_X0, Stopping, write_follower_log, write_stopped_car_log

from drivebet.cli import main
from drivebet.observation import ObservationConfig
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver
from eval.closed_loop.video import record_video
from eval.replay.episodes import ReplayConfig, replay_episodes
from eval.replay.render import EGO_COLOUR, LOGGED_COLOUR, PARTNER_COLOUR, REACTIVE_COLOUR, ReplayRecorder
from eval.replay.video import video_episodes
from eval.replay.world import ReplaySource

VIEW = ReplayConfig().video


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The replay tests' scenes: ``stopped`` (a driver keeping lane 0 hits a standing car after ~3 s) and
    ``follower`` (a car 40 m behind the ego)."""
    folder = tmp_path_factory.mktemp("video")
    return {"stopped": write_stopped_car_log(folder), "follower": write_follower_log(folder)}


def near(frame: np.ndarray, colour, tol: int = 12) -> np.ndarray:
    """(H, W) pixels within ``tol`` of ``colour`` in every channel (the GIF palette maps exactly; margin for safety)."""
    return (np.abs(frame.astype(int) - np.array(colour)[None, None]) <= tol).all(axis=-1)


def pixel(world_xy, ego_xy) -> tuple[int, int]:
    """(row, column) of a world point in a frame of an eastbound ego (yaw 0) at ``ego_xy``."""
    col = VIEW.ego_at * VIEW.width + VIEW.scale * (world_xy[0] - ego_xy[0])
    row = VIEW.height / 2 - VIEW.scale * (world_xy[1] - ego_xy[1])
    return int(round(row)), int(round(col))


def box_mask(shape, box, ego_xy, margin_px: int = 2) -> np.ndarray:
    """(H, W) the pixels of an axis-aligned ``box`` (x, y, yaw ~ 0, vx, vy, length, width), ``margin_px`` wider
    (narrower where negative)."""
    (r0, c0), (r1, c1) = pixel(box[:2] + [-box[5] / 2, box[6] / 2], ego_xy), pixel(box[:2] + [box[5] / 2, -box[6] / 2],
                                                                                   ego_xy)
    mask = np.zeros(shape, dtype=bool)
    mask[max(r0 - margin_px, 0):r1 + margin_px + 1, max(c0 - margin_px, 0):c1 + margin_px + 1] = True
    return mask


def replay(log_dir, mode, out_args, tmp_path, *extra):
    out = tmp_path / out_args
    rc = main(["eval", "replay", "--logs", str(log_dir), "--planner", "cv", "--mode", mode, *extra, "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "metrics.json").read_text())


def figures(metrics: dict) -> dict:
    """Every driver's episodes and aggregate (what a report states; the wall-clock timing left out)."""
    return {k: {"episodes": d["episodes"], "aggregate": d["aggregate"]} for k, d in metrics["drivers"].items()}


def test_scripted_crash_gif_shows_the_ego_and_its_partner_and_changes_no_figure(tmp_path, logs):
    for mode in ("non-reactive", "reactive"):
        out, metrics = replay(logs["stopped"], mode, f"video_{mode}", tmp_path, "--video")
        _, plain = replay(logs["stopped"], mode, f"plain_{mode}", tmp_path)
        assert figures(metrics) == figures(plain)               # drawing changes nothing
        names = sorted(p.name for p in out.glob("*.gif"))
        assert names == ["video_cv_ep000_stopped.gif", "video_log-tracked_ep000_stopped.gif",
                         "video_log_ep000_stopped.gif"]
        assert [out / n for n in ["video_cv_ep000_stopped.gif"]][0].as_posix() in metrics["videos"][0]
        assert "video_cv_ep000_stopped.gif" in (out / "report.md").read_text()
        (ep,) = metrics["drivers"]["cv"]["episodes"]
        assert ep["collided"] and ep["steps"] == 31              # contact after ~3 s: one frame per 0.1 s step
        frames = iio.imread(out / "video_cv_ep000_stopped.gif", index=None)
        assert frames.shape == (31, VIEW.height, VIEW.width, 3)
        centre = (VIEW.height // 2, int(VIEW.ego_at * VIEW.width))
        assert all(near(f, EGO_COLOUR)[centre] for f in frames)  # the view follows the ego
        # the standing car (x = 180 m, lane 0) is the crash partner: magenta from the first frame to the crash
        cv = ConstantVelocityDriver(ObservationConfig())
        source = ReplaySource(tuple(replay_episodes([str(logs["stopped"])], None, ReplayConfig())), mode)
        recorder = ReplayRecorder("cv", 1, VIEW)
        log = record_video(cv, source, 0, ClosedLoopConfig(), tmp_path / "again.gif", 0, recorder)
        assert log.crashed and log.partner[0] == pytest.approx(EGO_X0 + 130.0)
        for k, whole in ((0, 0.5), (-1, 0.2)):     # frame k: the state after step k + 1; at the crash the ego covers
            magenta = near(frames[k], PARTNER_COLOUR)  # part of it, in both the plan line crosses it
            ego_xy = log.state[k + 1 if k == 0 else k, :2]
            inside, core = (box_mask(magenta.shape, log.partner, ego_xy, m) for m in (2, -1))
            assert not magenta[~inside].any() and magenta[core].mean() > whole
        logged = iio.imread(out / "video_log_ep000_stopped.gif", index=None)
        assert not near(logged, PARTNER_COLOUR).any()            # the logged driver changed lanes: no partner


def test_reactive_agents_that_left_their_log_are_drawn_apart(tmp_path, logs):
    last = {}
    for mode in ("non-reactive", "reactive"):
        source = ReplaySource(tuple(replay_episodes([str(logs["follower"])], None, ReplayConfig())), mode)
        recorder = ReplayRecorder("stop", 1, VIEW)
        log = record_video(Stopping(ObservationConfig()), source, 0, ClosedLoopConfig(), tmp_path / f"{mode}.gif", 0,
                           recorder)
        frames = iio.imread(tmp_path / f"{mode}.gif", index=None)
        assert len(frames) == len(log.t) - 1 == len(recorder.snapshots)
        last[mode] = (log, frames[-1], recorder.snapshots[-1])
    log, frame, _ = last["non-reactive"]
    assert log.crashed and near(frame, PARTNER_COLOUR).sum() > 100      # the logged follower runs into it
    assert not near(frame, REACTIVE_COLOUR).any()
    log, frame, snap = last["reactive"]
    assert not log.crashed and not near(frame, PARTNER_COLOUR).any()
    row, col = pixel(snap.boxes[0, :2], log.state[-1, :2])              # the follower braked behind the ego
    assert snap.reacted.all() and near(frame, REACTIVE_COLOUR)[row, col]
    assert not near(frame, LOGGED_COLOUR).any()


def test_every_second_step_and_the_crash_frame(tmp_path, logs):
    out, metrics = replay(logs["stopped"], "reactive", "every2", tmp_path, "--video", "--video-episodes",
                          "--set", "video.every=2")
    # only the collision episodes: cv's; steps 1, 3, ..., 31 kept (the crash step is always kept)
    assert sorted(p.name for p in out.glob("*.gif")) == ["video_cv_ep000_stopped.gif"]
    assert len(iio.imread(out / "video_cv_ep000_stopped.gif", index=None)) == 16


def test_video_episodes_are_the_asked_ones_and_the_first_collisions():
    eps = [{"collided": c} for c in (False, True, False, True, True, True)]
    assert video_episodes(eps, [0], 2) == [0, 1, 3]
    assert video_episodes(eps, [4], 5) == [1, 3, 4, 5]
    assert video_episodes(eps, [], 0) == [] and video_episodes(eps, [2, 0], 0) == [0, 2]


def test_bad_video_input_exits_2_and_writes_nothing(tmp_path, logs, capsys):
    cases = [
        (["--video", "--video-episodes", "--video-crashes", "0"], "no episode to draw"),
        (["--video", "--video-episodes", "0", "3"], "3 not among the 1 replayed episode(s)"),
        (["--video", "--video-crashes", "-1"], "--video-crashes: must be >= 0"),
        (["--video-episodes", "0"], "--video-episodes: needs --video"),
        (["--video-crashes", "2"], "--video-crashes: needs --video"),
    ]
    for args, named in cases:
        out = tmp_path / "out"
        assert main(["eval", "replay", "--logs", str(logs["stopped"]), "--planner", "cv", *args,
                     "--out", str(out)]) == 2
        assert named in capsys.readouterr().err
        assert not out.exists() and not list(tmp_path.glob(".out*"))
