"""``drivebet.parallel`` on the local backend: task order, retries, a killed worker, bad options."""

import socket
import subprocess
import sys
from pathlib import Path

import pytest
from parallel_tasks import attempt_and_fail, die_once, square_late

import data_tools.highway.record as record
from drivebet import parallel
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import ConfigError, DataError
from drivebet.parallel import Backend, Task, run_tasks
from drivebet.scenelog import read_scenes_index

TINY_HW = str(default_config_path("tiny/highway.yaml"))


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_task_order(workers):
    out = list(run_tasks([Task(f"t{i}", square_late, (i,)) for i in range(5)], Backend("local", workers), "t", "task",
                         progress=False))
    assert [(o.index, o.name, o.value, o.error) for o in out] == [(i, f"t{i}", i * i, None) for i in range(5)]


def test_a_raising_task_is_tried_twice_then_reported_and_skipped(tmp_path, capsys):
    marker = str(tmp_path / "attempts")
    out = list(run_tasks([Task(f"t{i}", attempt_and_fail, (marker, i)) for i in (0, 1, 3)], Backend(), "t", "task",
                         progress=False))
    assert [o.value for o in out] == [100, None, 103]
    assert out[1].failed and out[1].error == "ValueError: no road here"
    assert Path(marker).read_text().split() == ["0", "1", "1", "3"]  # task 1 ran twice
    assert "task t1 failed: ValueError: no road here" in capsys.readouterr().err


def test_a_bad_input_error_is_raised_at_once_not_retried(tmp_path):
    marker = str(tmp_path / "attempts")
    with pytest.raises(DataError, match="some.csv: field 'x'"):
        list(run_tasks([Task(f"t{i}", attempt_and_fail, (marker, i)) for i in (2, 3)], Backend(), "t", "task",
                       progress=False))
    assert Path(marker).read_text().split() == ["2"]


def test_a_killed_local_worker_is_replaced_and_its_task_retried(tmp_path):
    marker = str(tmp_path / "died")
    out = list(run_tasks([Task(f"t{i}", die_once, (marker, i)) for i in range(4)], Backend("local", 2), "t", "task",
                         progress=False))
    assert Path(marker).exists()  # task 1 did die once
    assert [o.value for o in out] == [0, 10, 20, 30] and not any(o.failed for o in out)


def test_record_highway_leaves_out_an_episode_that_fails_twice_and_exits_nonzero(tmp_path, monkeypatch, capsys):
    calls = []
    real = record.record_episode

    def flaky(cfg, run_seed, episode):
        calls.append(episode)
        if episode == 1:
            raise RuntimeError("simulator fell over")
        return real(cfg, run_seed, episode)

    monkeypatch.setattr(record, "record_episode", flaky)
    out = tmp_path / "logs"
    rc = main(["data", "record-highway", "--config", TINY_HW, "--episodes", "2", "--seed", "0", "--out", str(out),
               "--set", "duration_s=1.0"])
    assert rc == 2
    assert calls == [0, 1, 1]
    err = capsys.readouterr().err
    assert ("1 episode(s) failed and was left out: hw-highway-fast-v0-0-0001 (RuntimeError: simulator fell over)"
            in err)
    assert [m.scene_id for m in read_scenes_index(out)] == ["hw-highway-fast-v0-0-0000"]  # the other is complete
    assert sorted(p.name for p in (out / "agents").iterdir()) == ["hw-highway-fast-v0-0-0000.parquet"]


def test_backend_options_are_checked(tmp_path, monkeypatch, capsys):
    out = tmp_path / "logs"
    args = ["data", "record-highway", "--config", TINY_HW, "--episodes", "1", "--out", str(out)]
    assert main([*args, "--address", "127.0.0.1:6379"]) == 2
    assert "--address: only with --backend ray" in capsys.readouterr().err
    real_find_spec = parallel.importlib.util.find_spec
    monkeypatch.setattr(parallel.importlib.util, "find_spec", lambda n: None if n == "ray" else real_find_spec(n))
    for cmd in (args, ["data", "build", "--logs", str(tmp_path), "--out", str(tmp_path / "s")],
                ["eval", "closed-loop", "--out", str(tmp_path / "r")]):
        assert main([*cmd, "--backend", "ray"]) == 2
        assert capsys.readouterr().err.strip().splitlines()[-1] == \
            "drivebet: error: --backend ray: ray is not installed (pip install -e .[ray])"
    assert not out.exists() and not (tmp_path / "s").exists() and not (tmp_path / "r").exists()
    with pytest.raises(ConfigError, match="unknown backend 'dask'"):
        Backend("dask")


def test_an_address_where_no_ray_cluster_runs_is_refused_at_once(tmp_path, capsys):
    pytest.importorskip("ray")
    with socket.socket() as s:  # a free loopback port: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "logs"
    rc = main(["data", "record-highway", "--config", TINY_HW, "--episodes", "1", "--out", str(out),
               "--backend", "ray", "--address", f"127.0.0.1:{port}"])
    assert rc == 2
    assert f"--address 127.0.0.1:{port}: no Ray cluster answers there" in capsys.readouterr().err
    assert not out.exists()


def test_the_local_backend_never_imports_ray(tmp_path):
    code = ("import sys; from drivebet.cli import main; "
            f"rc = main(['data', 'record-highway', '--config', {TINY_HW!r}, '--episodes', '2', "
            f"'--set', 'duration_s=0.5', '--out', {str(tmp_path / 'logs')!r}]); "
            "sys.exit(rc or ('ray' in sys.modules and 3))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
    assert len(read_scenes_index(tmp_path / "logs")) == 2
