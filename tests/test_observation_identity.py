"""build_observation gives byte-identical arrays to the builder of ``REFERENCE`` (the commit before its split into
ego_frame / perception / lane_features and its per-call speed-up): on recorded scenes batched as the sample
builder builds them (the known scene, a tiny highway-env recording, a SUMO scene with curves and ramps where
libsumo is installed) and on live highway-env states one at a time (B = 1), under several observation configs.
The reference arrays come from that commit's ``drivebet`` package (``git archive``) in a subprocess."""

from __future__ import annotations

import importlib.util
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from synthetic import write_known_log

import data_tools.build.sample as sample
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.observation import ObservationConfig, build_observation
from drivebet.road import RoadGeometry

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = "02b041b6dc041fc415014ce83bd809614c3f4e43"
CONFIGS = [
    {},
    {"neighbour_lookahead_s": 0.0},
    {"neighbour_lateral": True, "occlusion": True, "max_objects": 8},
    {"lanes_ahead": False},
    {"neighbours": False, "neighbour_lookahead_s": 0.0},
    {"lanes_ahead_step": 4.0, "lanes_ahead_points": 30, "perception_range": 60.0, "neighbour_lateral": True},
]
_BUILD = textwrap.dedent("""
    import pickle, sys
    import numpy as np
    import drivebet.observation as obs
    from drivebet.road import RoadGeometry
    assert obs.__file__.startswith(sys.argv[3]), obs.__file__
    inputs, configs = pickle.load(open(sys.argv[1], "rb"))
    out = {}
    for c, kw in enumerate(configs):
        cfg = obs.ObservationConfig(**kw)
        for i, (snap, road) in enumerate(inputs):
            for k, v in obs.build_observation(snap, RoadGeometry(road), cfg).items():
                out[f"{c}/{i}/{k}"] = v
    np.savez(sys.argv[2], **out)
""")


def _reference_tree(dest: Path) -> Path:
    """``drivebet`` of ``REFERENCE`` unpacked under ``dest``; skips without the repository's history."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", REFERENCE, "drivebet"], capture_output=True)
    if archive.returncode:
        pytest.skip(f"commit {REFERENCE[:7]} is not in this checkout: {archive.stderr.decode().strip()}")
    dest.mkdir()
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def _batched_inputs(tmp: Path, monkeypatch) -> list:
    """(snapshot, road) of every build_observation call of ``data build`` over the recorded scene logs."""
    tiny = default_config_path("tiny")
    logs = [write_known_log(tmp / "known", n_scenes=2)]
    assert main(["data", "record-highway", "--config", str(tiny / "highway.yaml"), "--episodes", "2",
                 "--out", str(tmp / "highway")]) == 0
    logs.append(tmp / "highway")
    if importlib.util.find_spec("libsumo") is not None:
        assert main(["data", "record-sumo", "--config", str(tiny / "sumo.yaml"), "--out", str(tmp / "sumo")]) == 0
        logs.append(tmp / "sumo")
    calls = []

    def recording(snap, geom, cfg, command=None):
        calls.append((snap, geom.road))
        return build_observation(snap, geom, cfg, command)

    monkeypatch.setattr(sample, "build_observation", recording)
    for i, log in enumerate(logs):
        assert main(["data", "build", "--config", str(tiny / "samples.yaml"), "--logs", str(log), "--out",
                     str(tmp / f"samples{i}"), "--set", "max_anchors_per_scene=400", "--no-progress"]) == 0
    return calls


def _live_inputs(states: int = 15) -> list:
    """(snapshot, road) of live highway-fast-v0 states, B = 1, as the latency bench and closed loop take them."""
    from eval.bench.latency import live_states
    from eval.closed_loop.world import snapshot

    return [(snapshot(world, track), world.road) for world, track in live_states(ObservationConfig(), states=states)]


def test_observations_are_byte_identical_to_the_reference_builder(tmp_path, monkeypatch):
    ref_tree = _reference_tree(tmp_path / "reference")
    inputs = _batched_inputs(tmp_path, monkeypatch) + _live_inputs()
    assert {len(s.ego_track) for s, _ in inputs} >= {1} and max(len(s.ego_track) for s, _ in inputs) > 100
    with open(tmp_path / "inputs.pkl", "wb") as f:
        pickle.dump((inputs, CONFIGS), f)
    env = {**os.environ, "PYTHONPATH": str(ref_tree)}
    subprocess.run([sys.executable, "-c", _BUILD, str(tmp_path / "inputs.pkl"), str(tmp_path / "ref.npz"),
                    str(ref_tree)], env=env, check=True, cwd=tmp_path)
    ref = np.load(tmp_path / "ref.npz")
    got = {}
    for c, kw in enumerate(CONFIGS):
        cfg = ObservationConfig(**kw)
        for i, (snap, road) in enumerate(inputs):
            for k, v in build_observation(snap, RoadGeometry(road), cfg).items():
                got[f"{c}/{i}/{k}"] = v
    assert sorted(got) == sorted(ref.files)
    differ = [k for k, v in got.items()
              if v.dtype != ref[k].dtype or v.shape != ref[k].shape or v.tobytes() != ref[k].tobytes()]
    assert differ == []
