"""Perturbation bursts (recovery data): rate, offsets, recovery under the expert, scenes.json, build, inspect."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from synthetic import known_scene, write_log

import data_tools.highway.record as record
from data_tools.build.pipeline import build_samples
from data_tools.highway.env import SIM_DT, make_env, step_simulation
from data_tools.highway.expert import ExpertConfig, install_expert
from data_tools.highway.noise import BurstInjector, NoiseConfig
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.io import write_json
from drivebet.samples import load_samples
from drivebet.scenelog import read_scene_log, read_scenes_index

TINY = Path(__file__).resolve().parent.parent / "configs" / "tiny" / "highway.yaml"
NOISY = ["noise.rate_per_min=20", "noise.min_interval_s=2", "noise.vehicles=all"]


def _fake_vehicles(n: int) -> list[SimpleNamespace]:
    return [SimpleNamespace(crashed=False, MAX_STEERING_ANGLE=np.pi / 3, action={"steering": 0.0, "acceleration": 0.0})
            for _ in range(n)]


def test_bursts_start_at_the_configured_rate_and_offset_the_controls_by_the_drawn_amounts():
    cfg = NoiseConfig(rate_per_min=6.0, duration_s=(0.5, 1.0), steer=(0.02, 0.08), accel=(0.5, 1.5), min_interval_s=2.0)
    inj = BurstInjector(cfg, np.random.default_rng(0), SIM_DT)
    vehicles, n_frames = _fake_vehicles(100), 3000  # 100 vehicles x 5 min
    steer, accel = np.zeros((n_frames, 100)), np.zeros((n_frames, 100))
    for f in range(n_frames):
        for v in vehicles:
            v.action = {"steering": 0.01, "acceleration": -0.2}  # what the vehicle's own controller chose
        inj.perturb(vehicles, f)
        steer[f] = [v.action["steering"] - 0.01 for v in vehicles]
        accel[f] = [v.action["acceleration"] + 0.2 for v in vehicles]
    free_frames = 0
    for j, v in enumerate(vehicles):
        iv = np.array(inj.intervals[id(v)])
        length = (iv[:, 1] - iv[:, 0] + 1)[iv[:, 1] < n_frames - 1]  # the last may be cut by the end
        assert length.min() >= 5 and length.max() <= 10  # 0.5 .. 1.0 s
        assert (iv[1:, 0] - iv[:-1, 1] > 20).all()  # > min_interval_s = 2 s between bursts
        on = np.zeros(n_frames, bool)
        for f0, f1 in iv:
            on[f0:f1 + 1] = True
            # one offset held over the burst, magnitude inside the configured range
            assert np.ptp(steer[f0:f1 + 1, j]) == 0 and 0.02 <= abs(steer[f0, j]) <= 0.08
            assert np.ptp(accel[f0:f1 + 1, j]) == 0 and 0.5 <= abs(accel[f0, j]) <= 1.5
        assert (steer[~on, j] == 0).all() and (accel[~on, j] == 0).all()  # untouched outside bursts
        # frames where a burst may start: not in one and past the interval after the last
        last_end = np.full(n_frames, -10**6)
        for f1 in iv[:, 1]:
            last_end[f1 + 1:] = f1
        free_frames += int((~on & (np.arange(n_frames) - last_end > 20)).sum())
    n_bursts = sum(len(inj.intervals[id(v)]) for v in vehicles)
    rate = n_bursts / (free_frames * SIM_DT / 60)
    assert rate == pytest.approx(6.0, rel=0.06)  # ~2100 bursts: 2 % standard error
    signs = np.sign(steer[steer != 0])
    assert 0.4 < (signs > 0).mean() < 0.6


def _drive_lone_expert(noise: NoiseConfig, frames: int) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
    """A lane-keeping expert alone at 25 m/s on a lane centre, driven ``frames`` steps with ``noise``:
    (its perturbed frame intervals, signed lateral offset (m) and heading error (rad) after each step)."""
    env = make_env("highway-fast-v0", {"lanes_count": 3, "vehicles_count": 0}, seed=0)
    keeps_lane = ExpertConfig(discretionary_rate=(0.0, 0.0), min_acc_gain=1e9, desired_speed=(25.0, 25.0))
    ego = install_expert(env, np.random.default_rng(0), keeps_lane)
    ego.position = env.unwrapped.road.network.get_lane(("0", "1", 1)).position(100.0, 0.0)
    ego.heading, ego.speed = 0.0, 25.0
    ego.on_state_update()
    ego.target_lane_index = ego.lane_index
    lane = env.unwrapped.road.network.get_lane(ego.lane_index)
    inj = BurstInjector(noise, np.random.default_rng(3), SIM_DT)
    lateral, heading = [], []
    for frame in range(1, frames + 1):
        step_simulation(env, lambda f=frame: inj.perturb([ego], f))
        lateral.append(lane.local_coordinates(ego.position)[1])
        heading.append(ego.heading - lane.heading_at(lane.local_coordinates(ego.position)[0]))
    env.close()
    return inj.intervals[id(ego)], np.array(lateral), np.array(heading)


def test_a_steering_burst_moves_the_expert_off_the_lane_centre_and_it_steers_back():
    one_burst = NoiseConfig(rate_per_min=1e9, duration_s=(1.0, 1.0), steer=(0.05, 0.05), accel=(0.0, 0.0),
                            min_interval_s=1e6)
    intervals, lateral, heading = _drive_lone_expert(one_burst, 80)
    lateral, heading = np.abs(lateral), np.abs(heading)
    assert intervals == [[1, 10]]  # frames 1..10: 1 s at 10 Hz
    # A held offset d = 0.05 rad at 25 m/s pulls towards d * v * 0.6 s = 0.75 m (time constant 0.6 s):
    # after 1 s about 0.75 * (1 - exp(-1 / 0.6)) = 0.6 m, less the heading loop's lag.
    assert 0.3 < lateral[9] < 0.75
    assert 0.02 < heading[:20].max() < 0.08
    assert lateral.argmax() < 15  # the expert turns back within half a second of the burst's end
    assert lateral[50:].max() < 0.05 and heading[50:].max() < 0.005  # back on the centre 4 s later


def test_a_lateral_hold_keeps_the_expert_parallel_to_its_lane_beside_the_centre_then_it_returns():
    one_hold = NoiseConfig(rate_per_min=1e9, hold_fraction=1.0, hold_offset_m=(0.4, 0.4), hold_duration_s=(3.0, 3.0),
                           accel=(0.0, 0.0), min_interval_s=1e6)
    intervals, lateral, heading = _drive_lone_expert(one_hold, 90)
    heading = np.abs(heading)
    assert intervals == [[1, 30]]  # frames 1..30: 3 s at 10 Hz
    side = np.sign(lateral[29])
    # the lane-keeping loop (time constant ~0.6 s) settles on the held line: the last second of the hold
    # at 0.4 m +- 2 cm, heading along the lane within 2 mrad, and never past the line
    assert np.abs(side * lateral[20:30] - 0.4).max() < 0.02 and heading[20:30].max() < 0.002
    assert (side * lateral[:30]).max() < 0.42
    assert np.abs(lateral[70:]).max() < 0.02 and heading[70:].max() < 0.005  # back on the centre 4 s after release
    # the steering law only saw the shifted position: the car itself was never moved
    assert np.abs(np.diff(lateral)).max() < 0.1


@pytest.fixture(scope="module")
def noisy_log(tmp_path_factory):
    cfg = load_config(TINY, record.HighwayRecordConfig, NOISY)
    out = tmp_path_factory.mktemp("noisy") / "logs"
    record.record_highway(cfg, 2, seed=0, out=out, workers=1, progress=False)
    return cfg, out


def test_perturbed_intervals_are_in_scenes_json_and_the_bytes_follow_the_seed(noisy_log, tmp_path):
    cfg, out = noisy_log
    metas, tables = read_scene_log(out)
    for m in metas:
        assert len(m.perturbed) >= 3 and set(m.perturbed) <= set(tables[m.scene_id]["agent_id"])
        for iv in m.perturbed.values():
            assert all(1 <= f0 <= f1 < m.n_frames for f0, f1 in iv)
        assert m.generator["noise_seed"] == record.noise_seed(0, int(m.scene_id[-4:]))
    again = tmp_path / "again"
    record.record_highway(cfg, 2, seed=0, out=again, workers=2, progress=False)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files and all((again / p).read_bytes() == (out / p).read_bytes() for p in files)
    # noise off: no intervals, and the traffic differs from the noisy recording
    quiet = tmp_path / "quiet"
    record.record_highway(load_config(TINY, record.HighwayRecordConfig), 1, seed=0, out=quiet, progress=False)
    (q,), qt = read_scene_log(quiet)
    assert q.perturbed == {} and not qt[q.scene_id].equals(tables[q.scene_id])


def test_noise_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="noise.vehicles"):
        load_config(TINY, record.HighwayRecordConfig, ["noise.vehicles=trucks"])
    with pytest.raises(ConfigError, match="noise.steer"):
        load_config(TINY, record.HighwayRecordConfig, ["noise.steer=[0.1,0.01]"])
    with pytest.raises(ConfigError, match="noise.hold_fraction"):
        load_config(TINY, record.HighwayRecordConfig, ["noise.hold_fraction=1.5"])


def _perturbed_known_log(folder: Path, interval: list[int]) -> Path:
    scenes = []
    for i in range(4):
        meta, df = known_scene(f"known-{i:03d}")
        meta.perturbed = {0: [interval]}
        scenes.append((meta, df))
    return write_log(folder, scenes)


def _ego0_anchor_frames(samples: Path) -> list[int]:
    frames = set()
    for split in ("train", "val", "test"):
        a = load_samples(samples, split)
        frames |= set(np.round(a["anchor_t"][a["ego_id"] == 0] / 0.1).astype(int).tolist())
    return sorted(frames)


def test_build_drops_anchors_whose_future_holds_a_perturbed_frame(tmp_path, tiny_build_config):
    clean = write_log(tmp_path / "clean", [known_scene(f"known-{i:03d}") for i in range(4)])
    build_samples([clean], tmp_path / "s_clean", tiny_build_config, progress=False)
    build_samples([_perturbed_known_log(tmp_path / "pert", [100, 109])], tmp_path / "s_pert", tiny_build_config,
                  progress=False)
    before, after = _ego0_anchor_frames(tmp_path / "s_clean"), _ego0_anchor_frames(tmp_path / "s_pert")
    assert before == list(range(0, 240, 5))  # 300 frames, 6 s = 60 frames of future
    # anchor a's target frames are a+1 .. a+60: dropped iff that range meets 100..109, i.e. 40 <= a <= 109;
    # the anchors at 110.. (burst in the history) stay: those are the recovery samples
    assert after == [a for a in before if not 40 <= a <= 109]
    a = load_samples(tmp_path / "s_pert", "train")
    other = load_samples(tmp_path / "s_clean", "train")
    assert (a["ego_id"] != 0).sum() == (other["ego_id"] != 0).sum()  # other egos keep every anchor


def test_inspect_counts_perturbed_frames_and_recovery_samples(tmp_path, capsys):
    log = _perturbed_known_log(tmp_path / "pert", [100, 109])
    assert main(["data", "inspect", str(log)]) == 0
    assert "perturbation bursts: 4 on 4 agents, 40 perturbed frames" in capsys.readouterr().out
    samples = tmp_path / "samples"
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--logs", str(log),
                 "--out", str(samples), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["data", "inspect", str(samples)]) == 0
    text = capsys.readouterr().out
    # ego 0 anchors 110, 115, ..., 135 lie within 3 s (30 frames) of the burst's last frame 109, in 4 scenes
    assert "recovery samples (anchor <= 3 s after a perturbation burst of its ego): 24" in text
    assert "|lane_lateral| (recovery):" in text
    assert main(["data", "inspect", str(samples), "--recovery-s", "1"]) == 0
    assert "its ego): 8" in capsys.readouterr().out  # 110, 115 per scene (0.1 and 0.6 s after frame 109)


@pytest.mark.parametrize("perturbed, message", [
    ({"0": [[10, 5]]}, r"'perturbed\[\"0\"\]\[0\]' is \[10, 5\]"),
    ({"0": [[1, 5], [5, 9]]}, r"'perturbed\[\"0\"\]\[1\]' is \[5, 9\].*sorted, disjoint"),
    ({"0": [[1, 300]]}, r"n_frames=300"),
    ({"0": [[1]]}, r"'perturbed\[\"0\"\]\[0\]' is \[1\]"),
    ({"car": [[1, 2]]}, r"'perturbed\[\"car\"\]': key must be an agent id"),
    ({"0": "1-5"}, r"must be a list of \[first, last\]"),
    ([[1, 2]], r"'perturbed' must be an object"),
])
def test_malformed_perturbed_intervals_are_a_clear_error(tmp_path, perturbed, message):
    log = write_log(tmp_path / "log", [known_scene("known-000")])
    index = read_scenes_index(log)[0].to_json()
    index["perturbed"] = perturbed
    write_json(log / "scenes.json", {"format": "drivebet-scenelog", "version": 1, "scenes": [index]})
    with pytest.raises(DataError, match=r"scenes.json: scenes\[0\] \(known-000\) field .*" + message):
        read_scenes_index(log)
