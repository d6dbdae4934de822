"""One ``--planner`` grammar: parsing every form, Planner.load overrides, and every command on the same specs."""

import json

import numpy as np
import pytest
import yaml

from drivebet import Planner, load_samples
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import ConfigError, DataError
from eval.closed_loop.evaluate import DriverSpec
from eval.planner_spec import PlannerSpec, parse_planner_spec, parse_planner_specs
from eval.planners import ConstantVelocityPlanner

TINY = default_config_path("tiny")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, known_log):
    """Samples built from the known scene and tiny runs on them: mlp, vqbet, ditflow (10 Euler steps) and
    ditflow3 (the same training with ``ditflow.steps: 3``)."""
    root = tmp_path_factory.mktemp("planner_spec")
    assert main(["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", str(known_log),
                 "--out", str(root / "samples"), "--no-progress"]) == 0
    out = {"samples": root / "samples"}
    for name, kind, extra in (("mlp", "mlp", []), ("vqbet", "vqbet", []), ("ditflow", "ditflow", []),
                              ("ditflow3", "ditflow", ["--set", "ditflow.steps=3"])):
        # one validation, at the last step: the saved weights do not depend on the plan's step count
        assert main(["train", "--config", str(TINY / f"{kind}.yaml"), "--data", str(root / "samples"),
                     "--out", str(root / name), "--set", "train.steps=20", "--set", "train.rvq_steps=20",
                     "--set", "train.val_every=20", *extra]) == 0
        out[name] = root / name
    return out


def test_each_form_gives_its_label_kind_and_options(runs):
    mlp, vqbet, ditflow = str(runs["mlp"]), str(runs["vqbet"]), str(runs["ditflow"])
    assert parse_planner_spec(f"base={mlp}") == PlannerSpec("base", "mlp", mlp, text=f"base={mlp}")
    bare = parse_planner_spec(vqbet)
    assert (bare.label, bare.kind, bare.run, bare.steps, bare.select_k) == ("vqbet", "vqbet", vqbet, None, 0)
    cv = parse_planner_spec("cv")
    assert (cv.label, cv.kind, cv.run, cv.is_reference) == ("cv", "cv", None, True)
    assert parse_planner_spec("const=cv").label == "const"
    assert parse_planner_spec("expert", expert=True).kind == "expert"
    steps = parse_planner_spec(f"flow@4={ditflow}")
    assert (steps.label, steps.kind, steps.steps, steps.overrides) == ("flow@4", "ditflow", 4, {"ditflow.steps": 4})
    both = parse_planner_spec(f"flow+select8@4={ditflow}", select=True)   # options in any order, label canonical
    assert (both.label, both.steps, both.select_k) == ("flow@4+select8", 4, 8)
    sel = parse_planner_spec(f"vqbet+select8={vqbet}", select=True)
    assert (sel.label, sel.select_k, sel.kind) == ("vqbet+select8", 8, "vqbet")
    assert DriverSpec.of(sel, "samples").label == "vqbet+select8"
    assert DriverSpec.of(both).planner == PlannerSpec("flow", "ditflow", ditflow, 4, 8)
    held = parse_planner_spec(f"v+commit2.5+route={vqbet}", select=True)
    assert (held.label, held.commit_s, held.route) == ("v+route+commit2.5", 2.5, True)
    assert DriverSpec.of(held).label == "v+route+commit2.5" and DriverSpec.of(held).commit_s == 2.5
    assert parse_planner_spec(f"v+commit0={vqbet}", select=True).label == "v+commit0"   # off for this one
    assert parse_planner_spec(f"v={vqbet}", select=True).commit_s is None                 # the config's
    with pytest.raises(ConfigError, match=r"v\+commit4: \+commit holds .* reads \[\]"):
        DriverSpec.of(parse_planner_spec(f"v+commit4={vqbet}", select=True), str(runs["samples"])).check()


def test_a_run_folder_named_like_a_reference_is_still_reachable(runs, tmp_path, monkeypatch):
    (tmp_path / "cv").symlink_to(runs["mlp"], target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    assert parse_planner_spec("cv").kind == "mlp"           # a folder holding config.json wins
    assert parse_planner_spec("./cv").run == "./cv"
    assert parse_planner_spec("expert", expert=True).is_reference   # no such folder


@pytest.mark.parametrize("text,select,expert,message", [
    ("runs/nowhere", False, False, "is neither a run folder nor one of ['cv', 'expert', 'expert-tracked']"),
    ("vqbet", False, False, "vqbet is neither a run folder"),
    ("x@3={vqbet}", False, False, "@3 sets integration steps (>= 1), which a vqbet planner does not take"),
    ("m+select4={mlp}", True, False, "+select4 needs a planner that samples K >= 1 different plans, not mlp"),
    ("v+select4={vqbet}", False, False, "+select4 is a closed-loop option"),
    ("cv@3=cv", False, False, "which a cv planner does not take"),
    ("expert", False, False, "this command cannot drive the highway-env expert"),
    ("x@fast={vqbet}", False, False, "option '@fast' is none of @STEPS, +selectK, +route, +commitS"),
    ("v+commit4={vqbet}", False, False, "+commit4 is a closed-loop option"),
    ("c+commit4=cv", True, False, "+commit4 holds a command-conditioned run's own lane changes"),
    ("v+select4+commit4={vqbet}", True, False, "without +selectK"),
    ("v+commit-1={vqbet}", True, False, "option '+commit-1' is none of"),
    ("a b={vqbet}", False, False, "name 'a b' must be letters"),
    ("={vqbet}", False, False, "expected NAME=RUN, RUN"),
])
def test_a_bad_spec_is_a_config_error_naming_it(runs, text, select, expert, message):
    text = text.format(mlp=runs["mlp"], vqbet=runs["vqbet"])
    with pytest.raises(ConfigError) as e:
        parse_planner_spec(text, select=select, expert=expert)
    assert f"--planner {text!r}" in str(e.value) and message in str(e.value)


def test_duplicate_labels_and_no_planner_are_refused(runs):
    with pytest.raises(ConfigError, match="label 'vqbet' is given twice"):
        parse_planner_specs([str(runs["vqbet"]), f"vqbet={runs['mlp']}"])
    with pytest.raises(ConfigError, match="give at least one planner"):
        parse_planner_specs([])
    assert [s.label for s in parse_planner_specs([str(runs["vqbet"]), f"v2={runs['vqbet']}", "cv"])] == [
        "vqbet", "v2", "cv"]


def test_a_missing_or_corrupt_config_json_is_a_data_error_naming_the_file(runs, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=str(tmp_path / "empty" / "config.json")):
        parse_planner_spec(str(tmp_path / "empty"))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text('{"model": "lstm"}')
    with pytest.raises(DataError, match=r"config.json: field 'model' is 'lstm'"):
        parse_planner_spec(f"x={bad}")


def test_build_gives_the_planner_object(runs):
    cv = parse_planner_spec("cv").build(features={"ego_state": [{"name": "a"}, {"name": "speed"}]},
                                        num_waypoints=4, dt=1.0)
    assert isinstance(cv, ConstantVelocityPlanner) and (cv.speed_column, cv.num_waypoints, cv.dt) == (1, 4, 1.0)
    planner = parse_planner_spec(str(runs["mlp"])).build()
    assert isinstance(planner, Planner) and planner.name == "mlp"
    with pytest.raises(ConfigError, match="cannot plan here"):
        parse_planner_spec("expert", expert=True).build()
    with pytest.raises(ConfigError, match="backend 'tensorrt'"):
        parse_planner_spec(str(runs["mlp"])).build(runtime="tensorrt")


def test_overrides_integrate_the_steps_asked_for_without_touching_the_run(runs):
    before = (runs["ditflow"] / "config.json").read_bytes()
    obs = load_samples(runs["samples"], "test", limit=8)
    default = Planner.load(runs["ditflow"])
    three = Planner.load(runs["ditflow"], overrides={"ditflow.steps": 3})
    trained3 = Planner.load(runs["ditflow3"])
    assert (default.model.steps, three.model.steps, three.cfg.ditflow.steps) == (10, 3, 3)
    for kwargs in ({"greedy": True}, {"num_samples": 4, "seed": 1}):
        a, b, c = (p.plan(obs, **kwargs).trajectories for p in (default, three, trained3))
        assert np.array_equal(b, c)                      # the same as a run configured with 3 steps
        assert np.abs(a - b).max() > 1e-3                # and not the 10-step plans
    assert (runs["ditflow"] / "config.json").read_bytes() == before
    with pytest.raises(ConfigError, match="'ditflow.stepz' is not a DiTFlowRunConfig setting"):
        Planner.load(runs["ditflow"], overrides={"ditflow.stepz": 3})
    with pytest.raises(ConfigError, match="ditflow.steps: must be >= 1"):
        Planner.load(runs["ditflow"], overrides={"ditflow.steps": 0})
    with pytest.raises(ConfigError, match="change the model's tensors"):
        Planner.load(runs["ditflow"], overrides={"ditflow.trunk.n_embd": 16})


def test_every_command_takes_the_same_three_specs(runs, tmp_path, capsys):
    samples = str(runs["samples"])
    specs = ["--planner", "cv", "--planner", f"mlp={runs['mlp']}", "--planner", str(runs["vqbet"])]
    labels = ["cv", "mlp", "vqbet"]
    cl_cfg = tmp_path / "closed_loop.yaml"
    cl_cfg.write_text(yaml.safe_dump({**yaml.safe_load((TINY / "closed_loop.yaml").read_text()), "duration_s": 1.0}))
    eval_cfg = str(TINY / "eval.yaml")
    assert main(["eval", "open-loop", *specs, "--data", samples, "--config", eval_cfg, "--limit", "16",
                 "--out", str(tmp_path / "ol"), "--no-progress"]) == 0
    assert main(["eval", "closed-loop", *specs, "--data", samples, "--config", str(cl_cfg), "--episodes", "1",
                 "--seed", "1000", "--out", str(tmp_path / "cl")]) == 0
    assert main(["eval", "probes", *specs, "--no-expert", "--config", str(TINY / "probes.yaml"),
                 "--out", str(tmp_path / "pr"), "--no-progress"]) == 0
    assert main(["bench", "planners", *specs, "--data", samples, "--repeats", "1", "--batch-repeats", "1",
                 "--out", str(tmp_path / "bench.json")]) == 0
    assert main(["eval", "compare", *specs, "--data", samples, "--eval-config", eval_cfg, "--limit", "16",
                 "--closed-loop-config", str(cl_cfg), "--episodes", "1", "--select", "2", "--repeats", "1",
                 "--batch-repeats", "1", "--out", str(tmp_path / "cmp"), "--no-progress"]) == 0
    capsys.readouterr()

    def read(*parts):
        return json.loads(tmp_path.joinpath(*parts).read_text())

    ol, cl, pr, bench, cmp = (read("ol", "metrics.json"), read("cl", "metrics.json"), read("pr", "metrics.json"),
                              read("bench.json"), read("cmp", "metrics.json"))
    assert list(ol["planners"]) == labels and [ol["planners"][n]["kind"] for n in labels] == ["cv", "mlp", "vqbet"]
    assert cl["order"] == ["expert", *labels]
    assert list(pr["planners"]) == labels and pr["planners"]["mlp"]["run"] == str(runs["mlp"])
    assert [r["name"] for r in bench["rows"]] == labels and bench["reference"] == "vqbet"
    assert bench["rows"][0]["parameters"] == 0 and bench["rows"][0]["best_step"] is None
    assert bench["rows"][1]["parameters"] == sum(p.numel() for p in Planner.load(runs["mlp"]).model.parameters())
    assert [r["name"] for r in cmp["rows"]] == labels
    assert sorted(cmp["closed_loop"]["drivers"]) == ["cv", "expert", "mlp", "vqbet", "vqbet+select2"]
    compared = read("cmp", "open_loop", "metrics.json")["planners"]
    for name in labels:       # one planner, one set of figures, whichever command asked for it
        assert compared[name]["l2_m"] == ol["planners"][name]["l2_m"]
        assert cmp["closed_loop"]["drivers"][name] == cl["drivers"][name]["aggregate"]
