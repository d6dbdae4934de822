"""``--backend ray`` writes the same bytes as the local backend; a task that raises twice is reported
and left out; a worker killed mid-task is retried. One local 2-CPU Ray instance serves the module."""

import json
import os
from pathlib import Path

import pytest
from parallel_tasks import attempt_and_fail, killed_once_then_record
from synthetic import known_scene

ray = pytest.importorskip("ray")

import data_tools.highway.record as record  # noqa: E402
from data_tools.highd.fixture import write_highd_fixture  # noqa: E402
from drivebet import parallel  # noqa: E402
from drivebet.cli import main  # noqa: E402
from drivebet.config import default_config_path, load_config  # noqa: E402
from drivebet.parallel import Backend, Task, run_tasks  # noqa: E402
from drivebet.scenelog import write_scenes_index  # noqa: E402

TINY_HW = str(default_config_path("tiny/highway.yaml"))
TINY_SAMPLES = str(default_config_path("tiny/samples.yaml"))
TINY_CL = str(default_config_path("tiny/closed_loop.yaml"))
TINY_SUMO = str(default_config_path("tiny/sumo.yaml"))
RAY = ["--backend", "ray"]


@pytest.fixture(scope="module", autouse=True)
def ray_cluster():
    """A local Ray instance with 2 CPUs; its workers import this folder's modules (the test tasks)."""
    tests = str(Path(__file__).resolve().parent)
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([tests, *([old] if old else [])])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR",
             object_store_memory=256 * 2**20)
    yield
    ray.shutdown()
    if old is None:
        del os.environ["PYTHONPATH"]
    else:
        os.environ["PYTHONPATH"] = old


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Two tiny highway episodes recorded locally (in-process) and with --backend ray."""
    root = tmp_path_factory.mktemp("ray_logs")
    args = ["data", "record-highway", "--config", TINY_HW, "--episodes", "2", "--seed", "3"]
    assert main([*args, "--out", str(root / "local")]) == 0
    assert main([*args, "--out", str(root / "ray"), *RAY]) == 0
    return root


def test_record_highway_on_ray_writes_the_local_bytes(logs):
    local, remote = _files(logs / "local"), _files(logs / "ray")
    assert sorted(local) == ["agents/hw-highway-fast-v0-3-0000.parquet", "agents/hw-highway-fast-v0-3-0001.parquet",
                             "files.json", "scenes.json"]
    assert local == remote


def test_data_build_on_ray_and_in_local_workers_writes_the_in_process_bytes(logs, tmp_path):
    args = ["data", "build", "--config", TINY_SAMPLES, "--logs", str(logs / "local"), "--no-progress",
            "--set", "splits={train: 0.5, val: 0.5, test: 0.0}"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), *RAY]) == 0
    assert main([*args, "--out", str(tmp_path / "workers"), "--workers", "2"]) == 0
    local = _files(tmp_path / "local")
    assert "train/gt_base.npy" in local and "val/gt_base.npy" in local and len(local) > 20
    assert local == _files(tmp_path / "ray")
    assert local == _files(tmp_path / "workers")


def test_closed_loop_on_ray_gives_the_local_figures(tmp_path):
    args = ["eval", "closed-loop", "--planner", "cv", "--episodes", "2", "--seed", "4", "--config", TINY_CL,
            "--set", "duration_s=3.0"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), *RAY]) == 0

    def figures(folder):  # metrics.json less the wall-clock timings
        m = json.loads((folder / "metrics.json").read_text())
        for d in m["drivers"].values():
            d.pop("timing")
        return m

    local = figures(tmp_path / "local")
    assert [e["episode"] for e in local["drivers"]["cv"]["episodes"]] == [0, 1]
    assert local == figures(tmp_path / "ray")


def test_record_sumo_on_ray_runs_each_scene_in_a_fresh_worker_and_writes_the_local_bytes(tmp_path):
    args = ["data", "record-sumo", "--config", TINY_SUMO, "--scenes", "2", "--seed", "0"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), *RAY]) == 0
    local = _files(tmp_path / "local")
    assert sorted(local) == ["agents/sumo-0-0000.parquet", "agents/sumo-0-0001.parquet", "files.json", "scenes.json"]
    assert local == _files(tmp_path / "ray")


def test_import_highd_on_ray_writes_the_local_bytes(tmp_path):
    for n, seed in ((1, 0), (2, 1)):
        meta, agents = known_scene(f"k{seed}")
        write_highd_fixture(meta, agents, tmp_path / "highD", n)
    args = ["data", "import-highd", "--root", str(tmp_path / "highD"), "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), *RAY]) == 0
    local = _files(tmp_path / "local")
    assert sorted(local) == ["agents/highd-01-000.parquet", "agents/highd-02-000.parquet", "files.json",
                             "scenes.json"]
    assert local == _files(tmp_path / "ray")


def test_a_task_that_raises_twice_on_ray_is_reported_and_skipped(tmp_path, capsys):
    marker = str(tmp_path / "attempts")
    out = list(run_tasks([Task(f"scene-{i}", attempt_and_fail, (marker, i)) for i in (0, 1, 3)], Backend("ray"), "t", "scene",
                         progress=False))
    assert [o.value for o in out] == [100, None, 103]
    assert out[1].error == "ValueError: no road here"
    assert sorted(Path(marker).read_text().split()) == ["0", "1", "1", "3"]  # task 1 ran twice
    assert "scene scene-1 failed: ValueError: no road here" in capsys.readouterr().err
    with pytest.raises(parallel.TasksFailed, match=r"1 scene\(s\) failed and was left out: scene-1 \(ValueError"):
        parallel.raise_failures("scene(s)", [o for o in out if o.failed])


@pytest.mark.parametrize("backend", [Backend("ray"), Backend("local", 2)], ids=["ray", "local"])
def test_a_worker_killed_mid_task_is_retried_and_the_output_is_identical(logs, tmp_path, backend):
    cfg = load_config(TINY_HW, record.HighwayRecordConfig)
    marker = str(tmp_path / "killed")
    tasks = [Task(f"episode {ep}", killed_once_then_record, (marker, cfg, 3, ep)) for ep in range(2)]
    out = tmp_path / "logs"
    metas, failures = parallel.write_scene_outcomes(run_tasks(tasks, backend, "t", "episode", progress=False), out,
                                                    "episode")
    write_scenes_index(out, metas)
    assert Path(marker).exists() and not failures
    assert _files(out) == _files(logs / "local")
