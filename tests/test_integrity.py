"""File lists: a flipped byte in any samples, scene-log or run file is reported by ``data verify`` naming it,
a truncated one fails its loader naming it, and record-sumo leaves nothing finished when interrupted
(``pipeline``: tests/conftest.py; tests damage copies)."""

import json
import re
import shutil

import pyarrow.parquet as pq
import pytest
from synthetic import known_scene

from drivebet.checkpoint import load_model
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import DataError
from drivebet.integrity import FILE_LIST, sha256_of
from drivebet.samples import load_samples, read_manifest
from drivebet.scenelog import read_scene_log

TINY = default_config_path("tiny")


def _copy(pipeline, tmp_path, name):
    shutil.copytree(pipeline / name, tmp_path / name)
    return tmp_path / name


def _flip_byte(path, at=None):
    raw = bytearray(path.read_bytes())
    at = len(raw) // 2 if at is None else at
    raw[at] ^= 0x01
    path.write_bytes(bytes(raw))


def _verify(path, capsys, *extra):
    capsys.readouterr()
    rc = main(["data", "verify", str(path), *extra])
    return rc, capsys.readouterr()


def test_every_writer_lists_each_file_with_its_size_and_sha256(pipeline):
    for name, expected in (("logs", {"scenes.json", *(f"agents/known-{i:03d}.parquet" for i in range(4))}),
                           ("samples", None), ("run", {"config.json", "stats.json", "model.safetensors",
                                                       "best.json", "log.jsonl"})):
        listing = json.loads((pipeline / name / FILE_LIST).read_text())
        files = listing["files"]
        if expected is not None:
            assert set(files) == expected, name
        for rel, entry in files.items():
            assert entry == {"size": (pipeline / name / rel).stat().st_size,
                             "sha256": sha256_of(pipeline / name / rel)}, f"{name}/{rel}"
    samples = json.loads((pipeline / "samples" / FILE_LIST).read_text())["files"]
    assert "manifest.json" in samples and "train/objects.npy" in samples and "test/gt_table.npy" in samples
    run = json.loads((pipeline / "run" / FILE_LIST).read_text())
    assert run["unlisted"] == ["checkpoint"]                 # the checkpoint has a list of its own
    assert set(json.loads((pipeline / "run" / "checkpoint" / FILE_LIST).read_text())["files"]) == {
        "config.json", "stats.json", "model.safetensors", "training_state.pt"}


def test_the_file_list_is_the_same_bytes_for_the_same_build(pipeline, tmp_path):
    assert main(["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", str(pipeline / "logs"),
                 "--out", str(tmp_path / "again"), "--no-progress"]) == 0
    assert (tmp_path / "again" / FILE_LIST).read_bytes() == (pipeline / "samples" / FILE_LIST).read_bytes()


@pytest.mark.parametrize("name", ["samples", "logs", "run"])
def test_an_intact_folder_verifies_with_exit_0(pipeline, capsys, name):
    rc, out = _verify(pipeline / name, capsys)
    assert rc == 0, out
    assert "intact" in out.out and "BAD" not in out.out


@pytest.mark.parametrize("name,file", [("samples", "train/objects.npy"), ("logs", "agents/known-002.parquet"),
                                       ("run", "model.safetensors"), ("run", "checkpoint/model.safetensors")])
def test_a_flipped_byte_is_reported_by_verify_naming_the_file(pipeline, tmp_path, capsys, name, file):
    folder = _copy(pipeline, tmp_path, name)
    _flip_byte(folder / file)
    rc, out = _verify(folder, capsys)
    assert rc == 2
    bad = [line for line in out.out.splitlines() if line.startswith("BAD")]
    assert len(bad) == 1 and bad[0].startswith(f"BAD  {folder / file}: sha256 differs: "
                                               f"{sha256_of(folder / file)[:12]}..."), out.out
    assert "1 of" in out.out.splitlines()[-1]
    rc, out = _verify(folder, capsys, "--sizes-only")     # same size: only the hash tells
    assert rc == 0


def test_missing_resized_and_extra_files_are_each_named(pipeline, tmp_path, capsys):
    folder = _copy(pipeline, tmp_path, "samples")
    (folder / "val" / "target.npy").unlink()
    with open(folder / "test" / "command.npy", "ab") as f:
        f.write(b"\0")
    (folder / "notes.txt").write_text("mine")
    rc, out = _verify(folder, capsys)
    assert rc == 2
    lines = out.out.splitlines()
    assert f"BAD  {folder}/test/command.npy: size differs" in "\n".join(lines)
    assert any(line.startswith(f"BAD  {folder}/val/target.npy: missing") for line in lines)
    assert any(line.startswith(f"warn {folder}/notes.txt: not in files.json") for line in lines)
    assert lines[-1].startswith(f"{folder}: 2 of ")


def test_a_folder_without_a_file_list_gets_a_clear_message(pipeline, tmp_path, capsys):
    folder = _copy(pipeline, tmp_path, "logs")
    (folder / FILE_LIST).unlink()
    rc, out = _verify(folder, capsys)
    assert rc == 2
    assert out.err.strip() == (f"drivebet: error: scene-log folder {folder}: has no file list (files.json): it was "
                               f"written before drivebet listed files, or not by drivebet; write it again to get one")
    read_scene_log(folder)                                      # loaders read it without checks


def test_verify_refuses_a_folder_that_is_no_drivebet_folder(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("x")
    rc, out = _verify(tmp_path, capsys)
    assert rc == 2 and "neither a samples folder" in out.err


def _truncate(path):
    path.write_bytes(path.read_bytes()[:-1])


def test_a_truncated_file_fails_its_loader_naming_it(pipeline, tmp_path):
    def fails(path, load):
        with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: .*size differs: "
                                            rf"{path.stat().st_size} bytes, .*files.json lists {path.stat().st_size + 1}"):
            load()

    samples = _copy(pipeline, tmp_path, "samples")
    _truncate(samples / "train" / "ego_state.npy")
    fails(samples / "train" / "ego_state.npy", lambda: load_samples(samples, "train"))
    fails(samples / "train" / "ego_state.npy", lambda: load_samples(samples, "train", mmap=True))
    load_samples(samples, "val")                                # the intact split still loads
    _truncate(samples / "manifest.json")
    fails(samples / "manifest.json", lambda: read_manifest(samples))

    logs = _copy(pipeline, tmp_path, "logs")
    _truncate(logs / "agents" / "known-001.parquet")
    fails(logs / "agents" / "known-001.parquet", lambda: read_scene_log(logs))

    run = _copy(pipeline, tmp_path, "run")
    _truncate(run / "model.safetensors")
    fails(run / "model.safetensors", lambda: load_model(run))


def test_a_reader_keeps_its_own_error_and_adds_the_size_difference(pipeline, tmp_path):
    logs = _copy(pipeline, tmp_path, "logs")
    path = logs / "agents" / "known-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop(["speed"]), path)
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: missing column 'speed' .*\(and "
                                        rf"{re.escape(str(path))}: size differs"):
        read_scene_log(logs)
    pq.write_table(table, path, compression="snappy")          # sound content, other bytes: the list tells
    with pytest.raises(DataError, match=rf"^{re.escape(str(path))}: size differs"):
        read_scene_log(logs)


def test_hashes_are_checked_by_loaders_on_request(pipeline, tmp_path, monkeypatch):
    run = _copy(pipeline, tmp_path, "run")
    _flip_byte(run / "model.safetensors", at=(run / "model.safetensors").stat().st_size - 3)  # inside a tensor
    load_model(run)                                             # sizes only: a flipped weight loads
    monkeypatch.setenv("DRIVEBET_VERIFY", "1")
    with pytest.raises(DataError, match=f"^{run}/model.safetensors: sha256 differs"):
        load_model(run)


def _known_scene_task(spec):
    """Scene task standing in for SUMO (spawned process, so module level)."""
    return known_scene(spec.scene_id, n_frames=50)


def test_record_sumo_interrupted_leaves_the_old_folder_whole_and_nothing_finished(tmp_path, monkeypatch):
    from data_tools.sumo import record
    from data_tools.sumo.config import SumoConfig
    from drivebet.config import load_config

    cfg = load_config(default_config_path("tiny/sumo.yaml"), SumoConfig)
    out = tmp_path / "logs"
    record.record_dataset(cfg, 1, 0, out, progress=False, task=_known_scene_task)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert set(map(str, before)) == {"scenes.json", FILE_LIST, "agents/sumo-0-0000.parquet"}

    def interrupted(folder, metas):
        assert (folder / "agents" / "sumo-0-0001.parquet").is_file()   # tables written, index not yet
        raise KeyboardInterrupt

    monkeypatch.setattr(record, "write_scenes_index", interrupted)
    with pytest.raises(KeyboardInterrupt):
        record.record_dataset(cfg, 2, 0, out, progress=False, task=_known_scene_task)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["logs"]          # no temporary folder left
