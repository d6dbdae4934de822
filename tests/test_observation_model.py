"""The optional observation arrays (lane points ahead, neighbours) through stats, normalisation,
the encoders and the planner; runs trained without them keep working."""

import numpy as np
import pytest
import torch

from data_tools.build.stats import _position_stats
from drivebet.config import default_config_path, load_config
from drivebet.errors import DataError
from drivebet.model.registry import MODEL_KINDS, build_model
from drivebet.normalize import Normalizer, feature_dims
from drivebet.planner import Planner
from drivebet.train_config import RunConfig

B, H, FE, K, FO, T, P = 3, 4, 11, 16, 10, 12, 10


def _obs(extra: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    obs = {"ego_history": rng.normal(size=(B, H, 4)).astype(np.float32), "ego_history_mask": np.ones((B, H), bool),
           "ego_state": rng.normal(size=(B, FE)).astype(np.float32),
           "objects": rng.normal(size=(B, K, FO)).astype(np.float32), "objects_mask": rng.random((B, K)) > 0.5,
           "command": np.zeros(B, np.int64)}
    if extra:
        obs.update(lanes_ahead=rng.normal(size=(B, 3, P, 2)).astype(np.float32),
                   lanes_ahead_mask=rng.random((B, 3, P)) > 0.3,
                   neighbours=rng.normal(size=(B, 6, 2)).astype(np.float32), neighbours_mask=rng.random((B, 6)) > 0.5)
    return obs


def _stats(extra: bool) -> dict:
    st = {"ego_history": {"mean": [0.0] * 4, "std": [1.0] * 4}, "ego_state": {"mean": [0.0] * FE, "std": [1.0] * FE},
          "objects": {"mean": [0.0] * FO, "std": [1.0] * FO}, "target": {"mean": [[0.0] * 3] * T, "std": [[1.0] * 3] * T}}
    if extra:
        st["lanes_ahead"] = {"mean": np.full((3, P, 2), 1.0).tolist(), "std": np.full((3, P, 2), 2.0).tolist()}
        st["neighbours"] = {"mean": np.zeros((6, 2)).tolist(), "std": np.ones((6, 2)).tolist()}
    return st


def test_position_stats_are_per_position_over_the_masked_samples():
    x = np.array([[[1.0], [5.0]], [[3.0], [7.0]], [[100.0], [9.0]]])          # (3 samples, 2 positions, 1)
    mask = np.array([[True, True], [True, False], [False, False]])
    st = _position_stats(x, mask, 0.1)
    assert st["mean"] == [[2.0], [5.0]] and st["std"] == [[1.0], [0.1]]      # position 1: one sample, std floored


def test_normalizer_keeps_optional_arrays_only_with_their_stats():
    raw = {k: torch.from_numpy(v) for k, v in _obs(True).items()}
    new = Normalizer(_stats(True)).observation(raw)
    m = raw["lanes_ahead_mask"]
    expected = (raw["lanes_ahead"] - 1.0) / 2.0 * m[..., None]
    assert torch.equal(new["lanes_ahead"], expected) and torch.equal(new["lanes_ahead_mask"], m)
    assert not new["neighbours"][~raw["neighbours_mask"]].any()
    old = Normalizer(_stats(False)).observation(raw)   # a run trained without them never sees them
    assert not set(old) & {"lanes_ahead", "lanes_ahead_mask", "neighbours", "neighbours_mask"}


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
@pytest.mark.parametrize("objects", ["pooled", "tokens"])
def test_every_kind_gets_the_lane_token_and_neighbours_and_old_dims_still_plan(kind, objects):
    cfg = load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig, [f"encoder.objects={objects}"])
    dims = dict(feature_dims(_obs(True)), horizon=T)
    assert dims["lane_rows"] == 3 and dims["lane_points"] == P and dims["neighbour_slots"] == 6
    old_dims = dict(feature_dims(_obs(False)), horizon=T)
    torch.manual_seed(0)
    new, old = build_model(cfg, dims), build_model(cfg, old_dims)
    for m in (new, old):
        enc = next(x for x in m.modules() if type(x).__name__ == "ObservationEncoder")
        assert enc.num_tokens == 1 + int(cfg.encoder.use_command) + (1 if m is new else 0) + (
            1 if objects == "pooled" else K)
        assert (enc.lanes is None) == (m is old) and enc.neighbours == (m is new)
    plan = Planner(new, cfg, dims, _stats(True)).plan(_obs(True), num_samples=2, seed=0)
    assert plan.trajectories.shape == (B, 2, T, 3) and np.isfinite(plan.trajectories).all()
    # the lanes are read by their token, the neighbours by the ego token: other values change those only
    enc = next(x for x in new.modules() if type(x).__name__ == "ObservationEncoder")
    planner = Planner(new, cfg, dims, _stats(True))
    moved = _obs(True)
    moved["lanes_ahead"] = moved["lanes_ahead"] + 5.0
    moved["neighbours"] = moved["neighbours"] + 5.0
    with torch.no_grad():
        a, b = (enc(planner.observation_tensors(o))[0] for o in (_obs(True), moved))
    slot = 1 + int(cfg.encoder.use_command)
    changed = (a - b).abs().amax(dim=(0, 2)) > 1e-6
    assert changed.tolist() == [i in (0, slot) for i in range(enc.num_tokens)]
    # a run trained before these arrays existed plans on observations that hold them (ignored)
    old_plan = Planner(old, cfg, old_dims, _stats(False))
    np.testing.assert_array_equal(old_plan.plan(_obs(True), num_samples=2, seed=0).trajectories,
                                  old_plan.plan(_obs(False), num_samples=2, seed=0).trajectories)
    with pytest.raises(DataError, match="no array gives 'lane_rows'"):
        Planner(new, cfg, dims, _stats(True)).plan(_obs(False))


def _split(extra: bool) -> dict[str, np.ndarray]:
    """B samples of every samples array (the observation of ``_obs``)."""
    rng, n = np.random.default_rng(1), B
    out = _obs(extra)
    out.update(target=rng.normal(size=(n, T, 3)).astype(np.float32), target_mask=np.ones((n, T), bool),
               gt_boxes=np.zeros((n, 2, T, 5), np.float32), gt_boxes_mask=np.zeros((n, 2, T), bool),
               scene_index=np.zeros(n, np.int32), ego_id=np.zeros(n, np.int32), anchor_t=np.zeros(n),
               anchor_pose=np.zeros((n, 3)))
    return out


def test_optional_arrays_round_trip_and_bad_ones_are_refused_by_name(tmp_path):
    from drivebet.sample_writer import write_samples
    from drivebet.samples import load_samples

    features = {"lanes_ahead": [{"name": "x", "unit": "m"}, {"name": "y", "unit": "m"}],
                "lanes_ahead_mask": [{"name": "valid", "unit": "bool"}],
                "neighbours": [{"name": "gap", "unit": "m"}, {"name": "closing", "unit": "m/s"}],
                "neighbours_mask": [{"name": "present", "unit": "bool"}]}
    manifest = {"features": features, "config": {}, "scenes": [], "stats": {}}
    split = _split(True)
    write_samples(tmp_path / "s", {"train": split}, manifest)
    got = load_samples(tmp_path / "s", "train")
    for k in ("lanes_ahead", "lanes_ahead_mask", "neighbours", "neighbours_mask"):
        np.testing.assert_array_equal(got[k], split[k])
    # a folder built without them loads without them
    write_samples(tmp_path / "old", {"train": _split(False)}, dict(manifest, features={}))
    assert "lanes_ahead" not in load_samples(tmp_path / "old", "train")
    # an array without its mask, arrays the manifest does not name, a missing file, NaN: refused by name
    bad = dict(split)
    del bad["neighbours_mask"]
    with pytest.raises(DataError, match="neighbours_mask.npy: missing array 'neighbours_mask'"):
        write_samples(tmp_path / "b1", {"train": bad}, manifest)
    with pytest.raises(DataError, match="lanes_ahead.npy: array 'lanes_ahead' is there but manifest field"):
        write_samples(tmp_path / "b2", {"train": split}, dict(manifest, features={}))
    (tmp_path / "s" / "train" / "neighbours.npy").unlink()
    with pytest.raises(DataError, match=r"train/neighbours.npy: missing array file"):
        load_samples(tmp_path / "s", "train")
    split["lanes_ahead"][1, 2, 3, 0] = np.nan
    with pytest.raises(DataError, match="array 'lanes_ahead' has NaN/inf at sample 1"):
        write_samples(tmp_path / "b3", {"train": split}, manifest)
