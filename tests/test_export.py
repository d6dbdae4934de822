"""drivebet export and the onnxruntime planner on tiny trained runs: equal greedy plans, seeded sampling,
the kinds that cannot export, bad run folders and mismatched export configs, the README's snippet."""

import ast
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_pipeline import record_and_build

from drivebet import Planner, load_samples
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.model.heads import draw_with_uniforms
from drivebet.onnx_planner import OnnxPlanner
from drivebet.samples import OBS_KEYS
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.latency import BLOCK, compare_backends, latency_report
from eval.planner_spec import parse_planner_specs

README = Path(__file__).resolve().parents[1] / "README.md"
KINDS = {"vqbet": ["rvq.residual=cv", "rvq.frame=lane", "encoder.objects=pooled"], "mlp": [], "bet": [],
         "ditflow": ["ditflow.steps=4"], "arbet": [],
         # the tiny config's own VQ-BeT (object tokens, ego frame, no residual) with a command, flat heads, no offsets
         "vqbet_tokens": ["encoder.use_command=true", "heads.sequential=false", "heads.offset=false"]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Tiny runs of every kind on recorded highway-env samples (with lane points and neighbours)."""
    root = tmp_path_factory.mktemp("export")
    data = record_and_build(root, 4, "{train: 0.5, val: 0.25, test: 0.25}")
    out = {"data": data}
    for kind, sets in KINDS.items():
        cfg = load_config(default_config_path(f"tiny/{kind.split('_')[0]}.yaml"), RunConfig,
                          ["train.steps=60", "train.rvq_steps=60", *sets])
        train(cfg, data, root / kind)
        out[kind] = root / kind
    return out


@pytest.fixture(scope="module")
def exports(runs, tmp_path_factory):
    root = tmp_path_factory.mktemp("exported")
    for kind in ("vqbet", "mlp", "bet", "ditflow", "vqbet_tokens"):
        assert main(["export", "--run", str(runs[kind]), "--out", str(root / kind)]) == 0
    return root


def test_exported_vqbet_gives_the_torch_planners_greedy_plans(runs, exports):
    obs = load_samples(runs["data"], "test", keys=OBS_KEYS)
    torch_planner, onnx_planner = Planner.load(runs["vqbet"]), Planner.load(exports / "vqbet")
    assert isinstance(onnx_planner, OnnxPlanner)
    assert (onnx_planner.name, onnx_planner.dims) == ("vqbet", torch_planner.dims)
    assert onnx_planner.cfg == torch_planner.cfg
    assert set(json.loads((exports / "vqbet" / "config.json").read_text())["graph"]["inputs"]) >= {
        "lanes_ahead", "lanes_ahead_mask", "neighbours", "neighbours_mask"}
    for s in (1, 3):
        a, b = torch_planner.plan(obs, num_samples=s, greedy=True), onnx_planner.plan(obs, num_samples=s, greedy=True)
        assert b.trajectories.shape == (len(obs["ego_state"]), s, 12, 3) and b.trajectories.dtype == np.float32
        assert np.abs(a.trajectories - b.trajectories).max() <= 1e-4
        assert np.array_equal(a.codes, b.codes) and b.codes.dtype == np.int64
        assert np.abs(a.probs - b.probs).max() <= 1e-5
    one = {k: v[:1] for k, v in obs.items()}                     # batch 1 runs in its own fixed-shape session
    assert np.abs(torch_planner.plan(one, greedy=True).trajectories
                  - onnx_planner.plan(one, greedy=True).trajectories).max() <= 1e-4
    bias = np.zeros((len(obs["ego_state"]), torch_planner.cfg.rvq.codebook_size), np.float32)
    bias[:, 3] = 50.0                                            # hysteresis strong enough to force code 3
    a, b = torch_planner.plan(obs, greedy=True, primary_bias=bias), onnx_planner.plan(obs, greedy=True,
                                                                                       primary_bias=bias)
    assert (b.codes[..., 0] == 3).all() and np.array_equal(a.codes, b.codes)
    assert np.abs(a.trajectories - b.trajectories).max() <= 1e-4


def _rows(obs, i):
    return {k: v[i:i + 1] for k, v in obs.items()}


@pytest.mark.parametrize("kind", ["vqbet", "vqbet_tokens"])
def test_the_batch_1_greedy_graph_gives_the_torch_planners_plan_on_every_test_sample(runs, exports, kind):
    obs = load_samples(runs["data"], "test", keys=OBS_KEYS)
    torch_planner, onnx_planner = Planner.load(runs[kind]), Planner.load(exports / kind)
    config = json.loads((exports / kind / "config.json").read_text())
    assert config["graph"]["greedy"]["file"] == "greedy.onnx" and onnx_planner.greedy is not None
    assert ("command" in config["graph"]["greedy"]["inputs"]) == (kind == "vqbet_tokens")
    a = torch_planner.plan(obs, greedy=True)
    for i in range(len(obs["ego_state"])):
        b = onnx_planner.plan(_rows(obs, i), greedy=True)
        assert b.trajectories.shape == (1, 1, 12, 3) and b.trajectories.dtype == np.float32
        assert np.abs(a.trajectories[i] - b.trajectories[0]).max() <= 1e-4
        assert np.array_equal(a.codes[i], b.codes[0]) and b.codes.dtype == np.int64
        assert np.abs(a.probs[i] - b.probs[0]).max() <= 1e-5
    three = onnx_planner.plan(_rows(obs, 0), num_samples=3, greedy=True)
    assert three.trajectories.shape == (1, 3, 12, 3) and (three.codes == three.codes[:, :1]).all()
    bias = np.zeros((1, torch_planner.cfg.rvq.codebook_size), np.float32)
    bias[0, 3] = 50.0                                              # the primary code forced through the bias
    a, b = torch_planner.plan(_rows(obs, 1), greedy=True, primary_bias=bias), onnx_planner.plan(
        _rows(obs, 1), greedy=True, primary_bias=bias)
    assert b.codes[0, 0, 0] == 3 and np.array_equal(a.codes, b.codes)
    assert np.abs(a.trajectories - b.trajectories).max() <= 1e-4 and np.abs(a.probs - b.probs).max() <= 1e-5


def test_the_greedy_hot_path_plans_as_the_checked_path_and_still_names_bad_input(exports, runs):
    planner = Planner.load(exports / "vqbet")
    one = _rows(load_samples(runs["data"], "test", limit=4, keys=OBS_KEYS), 2)
    assert planner._greedy_feed(one, None) is not None              # the builder's dtypes: no check, no copy
    wide = {k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in one.items()}
    assert planner._greedy_feed(wide, None) is None                  # float64: checked and converted first
    a, b = planner.plan(one, greedy=True), planner.plan(wide, greedy=True)
    assert np.array_equal(a.trajectories, b.trajectories) and np.array_equal(a.codes, b.codes)
    assert np.array_equal(a.probs, b.probs) and a.trajectories.shape == (1, 1, 12, 3)
    with pytest.raises(DataError, match="'object_features' is 5 but the model was trained with"):
        planner.plan(dict(one, objects=one["objects"][..., :5]), greedy=True)
    with pytest.raises(DataError, match="missing array 'command'"):
        planner.plan({k: v for k, v in one.items() if k != "command"}, greedy=True)
    with pytest.raises(DataError, match="primary_bias: shape"):
        planner.plan(one, greedy=True, primary_bias=np.zeros((1, 3), np.float32))


def test_the_greedy_graph_runs_the_decoder_where_the_codes_are_too_many_to_tabulate(runs, monkeypatch):
    import drivebet.export_greedy

    obs = load_samples(runs["data"], "test", limit=6, keys=OBS_KEYS)
    monkeypatch.setattr(drivebet.export_greedy, "MAX_TABLE", 1)
    planner, torch_planner = Planner.load(runs["vqbet"], backend="onnx"), Planner.load(runs["vqbet"])
    a = torch_planner.plan(obs, greedy=True)
    for i in range(6):
        b = planner.plan(_rows(obs, i), greedy=True)
        assert np.abs(a.trajectories[i] - b.trajectories[0]).max() <= 1e-4 and np.array_equal(a.codes[i], b.codes[0])


def test_backend_onnx_on_a_run_folder_plans_as_its_export(runs, exports):
    obs = load_samples(runs["data"], "test", limit=16, keys=OBS_KEYS)
    in_memory = Planner.load(runs["vqbet"], backend="onnx")
    assert isinstance(in_memory, OnnxPlanner)
    assert np.array_equal(in_memory.plan(obs, greedy=True).trajectories,
                          Planner.load(exports / "vqbet").plan(obs, greedy=True).trajectories)


@pytest.mark.parametrize("kind", ["mlp", "bet", "ditflow"])
def test_other_kinds_export_with_equal_greedy_plans(runs, exports, kind):
    obs = load_samples(runs["data"], "test", keys=OBS_KEYS)
    a = Planner.load(runs[kind]).plan(obs, num_samples=2, greedy=True)
    b = Planner.load(exports / kind).plan(obs, num_samples=2, greedy=True)
    assert b.trajectories.shape == a.trajectories.shape
    assert np.abs(a.trajectories - b.trajectories).max() <= 1e-4
    if kind == "bet":
        assert np.array_equal(a.codes, b.codes) and np.abs(a.probs - b.probs).max() <= 1e-5
    else:
        assert a.codes is None and b.codes is None and b.probs is None


def test_sampled_plans_are_seeded_and_decode_the_drawn_codes_as_torch_does(runs, exports):
    obs = load_samples(runs["data"], "test", limit=12, keys=OBS_KEYS)
    planner, torch_planner = Planner.load(exports / "vqbet"), Planner.load(runs["vqbet"])
    s1 = planner.plan(obs, num_samples=8, temperature=2.0, seed=5)
    s2 = planner.plan(obs, num_samples=8, temperature=2.0, seed=5)
    s3 = planner.plan(obs, num_samples=8, temperature=2.0, seed=6)
    assert np.array_equal(s1.trajectories, s2.trajectories) and np.array_equal(s1.codes, s2.codes)
    assert not np.array_equal(s1.codes, s3.codes)
    assert len(np.unique(s1.codes.reshape(-1, 2), axis=0)) > 1
    # the drawn codes decoded by the torch model: the same trajectories and probabilities
    model, nq = torch_planner.model, torch_planner.cfg.rvq.num_quantizers
    with torch.no_grad():
        h = model.encode(torch_planner.observation_tensors(obs)).repeat_interleave(8, 0)
        codes = torch.from_numpy(s1.codes.reshape(-1, nq))
        chunk = model.rvq.decode_codes(codes) + model.heads.offsets(h, codes)
        traj = torch_planner.normalizer.untarget(chunk.view(12, 8, 12, 3), torch.from_numpy(obs["ego_state"]))
        _, prob, _ = model.heads.select(h, lambda logits, i: codes[:, i])
    assert np.abs(traj.numpy() - s1.trajectories).max() <= 1e-4
    assert np.abs(prob.numpy().reshape(12, 8) - s1.probs).max() <= 1e-5
    # top_k = 1 leaves one code to draw: the greedy one
    top1 = planner.plan(obs, num_samples=4, top_k=1, seed=0)
    assert np.array_equal(top1.codes, planner.plan(obs, num_samples=4, greedy=True).codes)
    d1 = Planner.load(exports / "ditflow").plan(obs, num_samples=3, seed=1)
    assert np.array_equal(d1.trajectories, Planner.load(exports / "ditflow").plan(obs, num_samples=3, seed=1).trajectories)
    assert not np.array_equal(d1.trajectories[:, 0], d1.trajectories[:, 1])


def test_a_flow_export_runs_its_euler_loop_beside_the_graphs_at_any_step_count(runs, exports):
    folder = exports / "ditflow"
    flow = json.loads((folder / "config.json").read_text())["graph"]["flow"]
    assert (flow["steps"], flow["velocity"], flow["decode"]) == (4, "velocity.onnx", "decode.onnx")
    assert (folder / "velocity.onnx").is_file() and (folder / "decode.onnx").is_file()
    obs = load_samples(runs["data"], "test", keys=OBS_KEYS)
    one = {k: v[:1] for k, v in obs.items()}
    for steps in (1, 7):      # not the exported 4: the loop is outside the graphs
        a = Planner.load(runs["ditflow"], overrides={"ditflow.steps": steps}).plan(obs, num_samples=2, greedy=True)
        b = Planner.load(folder, overrides={"ditflow.steps": steps}).plan(obs, num_samples=2, greedy=True)
        assert np.abs(a.trajectories - b.trajectories).max() <= 1e-4
        b1 = Planner.load(folder, overrides={"ditflow.steps": steps}).plan(one, greedy=True)   # the N = 1 session
        assert np.abs(a.trajectories[:1, :1] - b1.trajectories).max() <= 1e-4
    four, seven = (Planner.load(folder, overrides={"ditflow.steps": k}).plan(one, greedy=True) for k in (4, 7))
    assert np.abs(four.trajectories - seven.trajectories).max() > 1e-3     # the step count reaches the plan
    assert np.array_equal(four.trajectories, Planner.load(folder).plan(one, greedy=True).trajectories)
    # sampled: temperature scales the start noise; temperature 0 is the greedy plan
    cold = Planner.load(folder).plan(one, num_samples=3, temperature=1e-9, seed=3)
    assert np.abs(cold.trajectories - four.trajectories).max() <= 1e-4
    with pytest.raises(ConfigError, match="ditflow.steps=0"):
        Planner.load(folder, overrides={"ditflow.steps": 0})
    with pytest.raises(ConfigError, match="graph is fixed"):
        Planner.load(folder, overrides={"ditflow.time_features": 8})
    with pytest.raises(ConfigError, match="graph is fixed"):
        Planner.load(exports / "bet", overrides={"ditflow.steps": 3})


@pytest.mark.parametrize("name", ["velocity.onnx", "decode.onnx"])
def test_a_flow_export_without_one_of_its_graphs_is_refused_naming_the_file(exports, tmp_path, name):
    folder = tmp_path / "export"
    shutil.copytree(exports / "ditflow", folder)
    (folder / name).unlink()
    with pytest.raises(DataError, match=re.escape(str(folder / name))):
        Planner.load(folder)
    (folder / name).write_bytes(b"not a graph")
    with pytest.raises(DataError, match=f"{name} unreadable"):
        Planner.load(folder)


def test_draws_from_uniforms_follow_softmax_within_the_top_k():
    logits = torch.tensor([[2.0, 1.0, 0.0, -1.0]]).expand(40000, 4)
    u = torch.from_numpy(np.random.default_rng(0).random(40000, dtype=np.float32))
    t, greedy = torch.tensor(1.0), torch.tensor(False)
    draws = draw_with_uniforms(logits, u, t, torch.tensor(4), greedy)
    freq = np.bincount(draws.numpy(), minlength=4) / 40000
    assert np.abs(freq - torch.softmax(logits[0], 0).numpy()).max() < 0.01
    top2 = np.bincount(draw_with_uniforms(logits, u, t, torch.tensor(2), greedy).numpy(), minlength=4) / 40000
    assert top2[2:].sum() == 0 and abs(top2[0] - 1 / (1 + np.exp(-1.0))) < 0.01
    hot = np.bincount(draw_with_uniforms(logits, u, torch.tensor(0.5), torch.tensor(4), greedy).numpy(), minlength=4)
    assert hot[0] / 40000 == pytest.approx(float(torch.softmax(logits[0] / 0.5, 0)[0]), abs=0.01)
    assert (draw_with_uniforms(logits, u, t, torch.tensor(4), torch.tensor(True)) == 0).all()


def test_export_repeats_the_same_bytes(runs, exports, tmp_path):
    assert main(["export", "--run", str(runs["vqbet"]), "--out", str(tmp_path / "again")]) == 0
    for name in ("model.onnx", "greedy.onnx", "config.json"):
        assert (tmp_path / "again" / name).read_bytes() == (exports / "vqbet" / name).read_bytes()
    assert main(["export", "--run", str(runs["ditflow"]), "--out", str(tmp_path / "flow")]) == 0
    for name in ("model.onnx", "velocity.onnx", "decode.onnx", "config.json"):
        assert (tmp_path / "flow" / name).read_bytes() == (exports / "ditflow" / name).read_bytes()


def test_arbet_does_not_export_and_says_why(runs, tmp_path, capsys):
    assert main(["export", "--run", str(runs["arbet"]), "--out", str(tmp_path / "ar")]) == 2
    err = capsys.readouterr().err
    assert "config.json" in err and "'arbet' cannot be exported" in err and "key/value cache" in err
    assert not (tmp_path / "ar").exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("missing", ["model.safetensors", "stats.json", "config.json"])
def test_an_incomplete_run_folder_exits_2_naming_the_file(runs, tmp_path, capsys, missing):
    run = tmp_path / "run"
    shutil.copytree(runs["mlp"], run)
    (run / missing).unlink()
    assert main(["export", "--run", str(run), "--out", str(tmp_path / "out")]) == 2
    assert str(run / missing) in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_unknown_kind_exits_2_naming_the_config(runs, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(runs["mlp"], run)
    header = json.loads((run / "config.json").read_text())
    header["model"] = header["run"]["model"] = "transformer9000"
    (run / "config.json").write_text(json.dumps(header))
    assert main(["export", "--run", str(run), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(run / "config.json") in err and "transformer9000" in err


@pytest.mark.parametrize(("field", "edit"), [
    ("dims.objects", lambda c: c["dims"].update(objects=c["dims"]["objects"] - 1)),
    ("dims.lane_points", lambda c: c["dims"].update(lane_points=3)),
    ("features.ego_state", lambda c: c["features"]["ego_state"].pop()),
    ("graph.inputs.command", lambda c: c["graph"]["inputs"].update(command={"dtype": "int64", "shape": ["batch"]})),
    ("graph.greedy.inputs", lambda c: c["graph"]["greedy"]["inputs"].pop(0)),
])
def test_an_export_whose_config_does_not_match_its_graph_is_refused_naming_the_field(exports, tmp_path, field, edit):
    folder = tmp_path / "export"
    shutil.copytree(exports / "vqbet", folder)
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(DataError, match=re.escape(f"'{field}'")):
        Planner.load(folder)
    with pytest.raises(DataError, match=re.escape(f"'{field}'")):
        Planner.load(folder, backend="onnx")


def test_an_export_without_its_greedy_graph_is_refused_naming_the_file(exports, tmp_path):
    folder = tmp_path / "export"
    shutil.copytree(exports / "vqbet", folder)
    (folder / "greedy.onnx").unlink()
    with pytest.raises(DataError, match=re.escape(str(folder / "greedy.onnx"))):
        Planner.load(folder)
    (folder / "greedy.onnx").write_bytes(b"not a graph")
    with pytest.raises(DataError, match="greedy.onnx unreadable"):
        Planner.load(folder)


def test_an_observation_of_another_layout_is_refused_naming_the_field(runs, exports):
    obs = load_samples(runs["data"], "test", limit=4, keys=OBS_KEYS)
    planner = Planner.load(exports / "vqbet")
    with pytest.raises(DataError, match="'object_features' is 9"):
        planner.plan(dict(obs, objects=obs["objects"][..., :-1]))
    with pytest.raises(DataError, match="'lane_points'"):
        planner.plan({k: v for k, v in obs.items() if not k.startswith("lanes_ahead")})


def test_readme_snippet_plans_with_numpy_and_onnxruntime_alone(runs, exports, tmp_path):
    text = README.read_text()
    section = text[text.index("## Export and run outside this repository"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    imported = {a.name.split(".")[0] for n in ast.walk(ast.parse(code)) if isinstance(n, ast.Import | ast.ImportFrom)
                for a in (n.names if isinstance(n, ast.Import) else [ast.alias(n.module or "")])}
    assert imported == {"json", "numpy", "onnxruntime"}
    assert len(code.strip().splitlines()) <= 14
    obs = load_samples(runs["data"], "test", limit=5, keys=OBS_KEYS)
    np.savez(tmp_path / "observation.npz", **obs)
    shutil.copytree(exports / "vqbet", tmp_path / "export")
    subprocess.run([sys.executable, "-c", code + "\nnp.save('plan.npy', plan)\n"], cwd=tmp_path, check=True)
    plan = np.load(tmp_path / "plan.npy")
    assert plan.shape == (5, 1, 12, 3)
    assert np.abs(plan - Planner.load(runs["vqbet"]).plan(obs, greedy=True).trajectories).max() <= 1e-4


def test_latency_report_times_both_runtimes_and_the_decision_in_its_parts(runs):
    specs = parse_planner_specs([f"vq={runs['vqbet']}", "cv"])
    result, lines = latency_report(specs, runs["data"], k=4, calls=3, batch_calls=2)
    names = ["vq torch", "vq onnx"]
    assert list(result["plans"]) == names and result["reference"] == "vq onnx"
    for name in names:
        per = result["plans"][name]
        assert list(per) == ["greedy_b1", "k4_b1", "greedy_b256"]
        assert [per[c]["calls"] for c in per] == [3, 3, 2]
        assert all(0 < per[c]["p50_ms"] <= per[c]["p90_ms"] <= per[c]["p99_ms"] for c in per)
        assert per["greedy_b256"]["throughput_per_s"] == pytest.approx(256e3 / per["greedy_b256"]["p50_ms"])
        parts = result["decision"][name]
        assert set(parts) == {"observation", "plan", "reference", "total"}
        # up to 50 live states (fewer when the constant-velocity ego crashes first), one call each at calls=3
        assert len({parts[p]["calls"] for p in parts} | {result["decision"]["vq torch"]["plan"]["calls"]}) == 1
        assert 5 <= parts["plan"]["calls"] <= 50
    assert result["p50_x_ref"]["vq onnx"] == {"greedy_b1": 1.0, "k4_b1": 1.0, "greedy_b256": 1.0}
    assert any("closed-loop decision" in line for line in lines) and lines[0].startswith("planner")


class _Sleeper:
    """A planner whose every call takes ``ms`` milliseconds (a stand-in for a slow one: DiTFlow-100)."""

    def __init__(self, ms: float) -> None:
        self.ms, self.calls = ms, 0

    def plan(self, obs, **kwargs):
        self.calls += 1
        if self.ms:
            time.sleep(self.ms / 1e3)


def test_the_latency_time_cap_stops_a_slow_planner_and_leaves_a_fast_one_all_its_calls():
    obs = {"ego_state": np.zeros((4, 3), np.float32)}
    fast, slow = _Sleeper(0.0), _Sleeper(2.0)
    # slow: each call >= 2 ms, so its calls of one kind stop once 0.05 s are spent: at most 25 + 1 of them
    out = compare_backends({"fast": fast, "slow": slow}, obs, k=2, calls=3 * BLOCK, batch_size=8, batch_calls=40,
                           warmup=0, max_s=0.05)
    assert [out["fast"][c]["calls"] for c in out["fast"]] == [3 * BLOCK, 3 * BLOCK, 40]
    assert all(2 <= out["slow"][c]["calls"] <= 26 for c in out["slow"]), out["slow"]
    assert out["slow"]["greedy_b1"]["p50_ms"] >= 2.0
    uncapped = compare_backends({"slow": _Sleeper(2.0)}, obs, k=2, calls=2 * BLOCK, batch_size=8, batch_calls=1,
                                warmup=0)
    assert uncapped["slow"]["greedy_b1"]["calls"] == 2 * BLOCK


class _ColdAfterOthers:
    """A planner whose first call after another planner's call is slow (its caches cold: 20 ms), the rest fast."""

    last = None

    def plan(self, obs, **kwargs):
        cold, _ColdAfterOthers.last = _ColdAfterOthers.last is not self, self
        time.sleep(0.02 if cold else 0.0)


def test_each_turn_starts_with_untimed_calls_so_no_timed_call_follows_another_planners():
    obs = {"ego_state": np.zeros((4, 3), np.float32)}
    out = compare_backends({"a": _ColdAfterOthers(), "b": _ColdAfterOthers()}, obs, k=2, calls=2 * BLOCK,
                           batch_size=8, batch_calls=2, warmup=0)
    for name in ("a", "b"):
        for call in ("greedy_b1", "k2_b1"):
            assert out[name][call]["calls"] == 2 * BLOCK
            assert out[name][call]["p99_ms"] < 10.0, out[name]      # without the turn's warm-up: 2 of 100 calls 20 ms


def test_latency_report_times_an_export_folder_on_onnx_only(runs, exports):
    specs = parse_planner_specs([f"vq={runs['vqbet']}", f"vqx={exports / 'vqbet'}"])
    result, lines = latency_report(specs, runs["data"], k=2, calls=2, batch_calls=1, budget=False, max_s=10.0)
    assert list(result["plans"]) == ["vq torch", "vq onnx", "vqx onnx"]
    assert result["reference"] == "vq onnx" and result["max_s"] == 10.0
    assert any(line.startswith("vqx onnx") for line in lines)


def test_an_export_plans_in_eval_open_loop_and_a_mismatched_one_exits_2_naming_the_field(runs, exports, tmp_path,
                                                                                         capsys):
    assert main(["eval", "open-loop", "--planner", f"onnx={exports / 'vqbet'}", "--planner", f"torch={runs['vqbet']}",
                 "--data", str(runs["data"]), "--out", str(tmp_path / "ol")]) == 0
    rows = [line.split("|")[2:] for line in (tmp_path / "ol" / "report.md").read_text().splitlines()
            if line.startswith(("| onnx |", "| torch |"))]
    # the four greedy L2 / collision tables: the same figures, row for row (sampled metrics draw differently)
    assert len(rows) > 8 and rows[0:8:2] == rows[1:8:2]
    folder = tmp_path / "bad"
    shutil.copytree(exports / "vqbet", folder)
    config = json.loads((folder / "config.json").read_text())
    config["dims"]["objects"] = 8
    (folder / "config.json").write_text(json.dumps(config))
    capsys.readouterr()
    assert main(["eval", "open-loop", "--planner", f"bad={folder}", "--data", str(runs["data"]),
                 "--out", str(tmp_path / "ol_bad")]) == 2
    assert "'dims.objects' is 8" in capsys.readouterr().err and not (tmp_path / "ol_bad").exists()
