"""Fuzz the scene-log and samples readers: every damaged input is refused with a DataError naming the file,
or read and then handled by the builder / loader; none ends in another exception (a traceback)."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from synthetic import known_scene, write_log

from data_tools.build.config import BuildConfig
from data_tools.build.pipeline import build_samples
from data_tools.build.sample import scene_samples
from drivebet.config import default_config_path, load_config
from drivebet.errors import DataError
from drivebet.samples import ARRAYS, load_samples, read_manifest
from drivebet.scenelog import AGENT_COLUMNS, read_scene_agents, read_scene_log, read_scenes_index
from eval.bench.model import synthetic_samples

SID = "known-000"
FLOATS = [c for c, (d, _) in AGENT_COLUMNS.items() if d.startswith("float")]
INTS = [c for c, (d, _) in AGENT_COLUMNS.items() if d.startswith("int")]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scene")
    write_log(folder, [known_scene(SID)])
    return folder, pq.read_table(folder / "agents" / f"{SID}.parquet")


def _table_mutations(table: pa.Table, rng: np.random.Generator) -> list[tuple[str, object]]:
    """(name, damaged table or raw bytes) pairs covering each kind of damage on every column."""
    df = table.to_pandas()
    out: list[tuple[str, object]] = []
    for c in AGENT_COLUMNS:
        out.append((f"drop {c}", table.drop_columns([c])))
        out.append((f"rename {c}", table.rename_columns([f"{n}_x" if n == c else n for n in table.column_names])))
        out.append((f"{c} as text", df.assign(**{c: df[c].astype(str)})))
        out.append((f"{c} as bool", df.assign(**{c: df[c] != df[c].iloc[0]})))
        out.append((f"{c} as category", df.assign(**{c: df[c].astype("category")})))
    for c in FLOATS + INTS:
        row = int(rng.integers(len(df)))
        for v in ([np.nan, np.inf, -np.inf, 1e300, -1e300, 3.5e9] if c in FLOATS else [2**31 - 1, -(2**31), 2**40]):
            bad = df.copy()
            bad[c] = bad[c].astype("float64" if c in FLOATS or abs(v) < 2**31 else "int64")
            bad.loc[row, c] = v
            out.append((f"{c}[{row}] = {v}", bad))
    for c in ("frame", "t", "agent_id"):
        bad = df.copy()
        bad.loc[5, c] = bad.loc[4, c]
        out.append((f"duplicated {c}", bad))
    out.append(("shuffled rows", df.sample(frac=1.0, random_state=1)))
    out.append(("duplicated row", pa.concat_tables([table, table.slice(10, 1)])))
    out.append(("no rows", table.slice(0, 0)))
    out.append(("extra column", df.assign(extra=1.0)))
    out.append(("float16 x", df.assign(x=df["x"].astype("float16"))))
    out.append(("negative length", df.assign(length=-df["length"])))
    out.append(("agent type 7", df.assign(agent_type=np.int8(7))))
    out.append(("lane id -5", df.assign(lane_id=np.int32(-5))))
    out.append(("frame past the scene", df.assign(frame=df["frame"] + 10_000)))
    return out


def _write(path, damaged) -> None:
    if isinstance(damaged, bytes):
        path.write_bytes(damaged)
        return
    table = damaged if isinstance(damaged, pa.Table) else pa.Table.from_pandas(damaged, preserve_index=False)
    pq.write_table(table, path)


def test_fuzzed_agent_tables_are_refused_by_name_or_built_without_error(scene, tmp_path):
    folder, table = scene
    meta = read_scenes_index(folder)[0]
    cfg = load_config(default_config_path("tiny/samples.yaml"), BuildConfig)
    good = pq.read_table(folder / "agents" / f"{SID}.parquet")
    raw = (folder / "agents" / f"{SID}.parquet").read_bytes()
    rng = np.random.default_rng(0)
    cases = _table_mutations(good, rng) + [
        ("empty file", b""), ("truncated", raw[: len(raw) // 2]), ("garbage", rng.bytes(4096)),
        ("flipped bytes", raw[:100] + bytes(b ^ 0xFF for b in raw[100:400]) + raw[400:]),
    ]
    (tmp_path / "agents").mkdir()
    path = tmp_path / "agents" / f"{SID}.parquet"
    refused = handled = 0
    for name, damaged in cases:
        _write(path, damaged)
        try:
            df = read_scene_agents(tmp_path, SID, n_frames=meta.n_frames)
        except DataError as e:
            assert str(path) in str(e) and "\n" not in str(e), (name, e)
            refused += 1
            continue
        samples = scene_samples(meta, df, 0, cfg, str(path))     # what is accepted builds
        assert all(np.isfinite(samples[k]).all() for k in ("objects", "target", "ego_state")), name
        handled += 1
    assert refused >= 0.8 * len(cases) and handled >= 4, (refused, handled)


@pytest.mark.parametrize("text", ["", "{", "[]", "null", '{"format": "drivebet-scenelog"}',
                                  '{"format": "drivebet-scenelog", "scenes": {}}', "binary"])
def test_damaged_scenes_index_is_refused_by_name(tmp_path, text):
    write_log(tmp_path, [known_scene(SID)])
    _refused_when_written(tmp_path / "scenes.json", text, lambda: read_scene_log(tmp_path))


def _refused_when_written(path, text, read):
    """Write ``text`` (``binary``: bytes that are not UTF-8) to ``path``; ``read`` must raise DataError naming it."""
    if text == "binary":
        path.write_bytes(b"\xff\xfe\x00garbage")
    else:
        path.write_text(text)
    with pytest.raises(DataError, match=str(path)):
        read()


@pytest.mark.parametrize("field,value", [("dt", "0.1"), ("dt", -0.1), ("n_frames", 0), ("n_frames", 2.5),
                                         ("ego_candidates", "all"), ("ego_candidates", [1.5]), ("crash_frame", "x"),
                                         ("road", {"lanes": [{"lane_id": 0, "width": 3.5, "centerline": [[0, 0]]}]}),
                                         ("road", {"lanes": [{"lane_id": 0, "width": -1.0,
                                                              "centerline": [[0, 0], [1, 0]]}]}),
                                         ("road", {"lanes": [{"lane_id": 0, "width": 3.5,
                                                              "centerline": [[0, 0], [1, None]]}]}),
                                         ("road", "straight"), ("unknown_key", 1)])
def test_scene_metadata_with_wrong_types_or_values_is_refused_by_field(tmp_path, field, value):
    write_log(tmp_path, [known_scene(SID)])
    path = tmp_path / "scenes.json"
    index = json.loads(path.read_text())
    index["scenes"][0][field] = value
    path.write_text(json.dumps(index))
    with pytest.raises(DataError, match=str(path)) as e:
        read_scenes_index(tmp_path)
    assert field in str(e.value) or "malformed" in str(e.value)


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return synthetic_samples(tmp_path_factory.mktemp("samples"), 64, 16, seed=0)


def _array_mutations(a: np.ndarray, key: str) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = [("float16", a.astype(np.float16)), ("extra dim", a[..., None]),
                                     ("one sample less", a[:-1]), ("object", a.astype(object))]
    if a.dtype.kind == "f":
        for v in (np.nan, np.inf):
            b = a.copy()
            b.reshape(-1)[len(b.reshape(-1)) // 2] = v
            out.append((f"{v}", b))
    return out


def test_fuzzed_sample_arrays_are_refused_by_name_for_every_reader(samples, tmp_path):
    import shutil

    stored = sorted(p.stem for p in (samples / "train").glob("*.npy"))
    direct = tuple(k for k in ARRAYS if k in stored)          # per-sample arrays stored as they are loaded
    refused = cases_run = 0
    for key in direct:
        good = np.load(samples / "train" / f"{key}.npy")
        raw = (samples / "train" / f"{key}.npy").read_bytes()
        cases = _array_mutations(good, key) + [(b"", "empty file"), (raw[: len(raw) // 2], "truncated"),
                                               (b"\x93NUMPY garbage" + raw[14:], "bad header"), (None, "missing")]
        for damaged, _ in ((c[1], c[0]) if isinstance(c[1], np.ndarray) else c for c in cases):
            folder = tmp_path / f"{key}-{cases_run}"
            shutil.copytree(samples, folder)
            path = folder / "train" / f"{key}.npy"
            if damaged is None:
                path.unlink()
            elif isinstance(damaged, bytes):
                path.write_bytes(damaged)
            else:
                np.save(path, damaged, allow_pickle=True)
            # everything, and what training reads: a subset of keys, memory-mapped
            for reader in (lambda f=folder: load_samples(f, "train"),
                           lambda f=folder: load_samples(f, "train", keys=direct, mmap=True)):
                with pytest.raises(DataError, match=str(path)):
                    reader()
                refused += 1
            cases_run += 1
            shutil.rmtree(folder)
    assert cases_run == sum(len(_array_mutations(np.load(samples / "train" / f"{k}.npy"), k)) + 4 for k in direct)
    assert refused == 2 * cases_run and len(direct) >= 12


@pytest.mark.parametrize("text", ["", "{", "[]", "null", '"samples"', '{"format": "drivebet-samples"}',
                                  "binary"])
def test_damaged_manifest_is_refused_by_name(samples, tmp_path, text):
    import shutil

    folder = tmp_path / "s"
    shutil.copytree(samples, folder)
    _refused_when_written(folder / "manifest.json", text, lambda: read_manifest(folder))


def test_manifest_count_that_disagrees_with_the_arrays_is_refused(samples, tmp_path):
    import shutil

    folder = tmp_path / "s"
    shutil.copytree(samples, folder)
    m = json.loads((folder / "manifest.json").read_text())
    m["splits"]["train"]["n"] = 65
    (folder / "manifest.json").write_text(json.dumps(m))
    (folder / "files.json").unlink()   # else the file list tells first that the manifest changed
    with pytest.raises(DataError, match="splits.train.n"):
        load_samples(folder, "train")


def test_build_refuses_a_frame_number_past_the_scene_before_allocating_for_it(tmp_path):
    meta, df = known_scene(SID)
    df.loc[7, "frame"] = 2**31 - 1       # dense arrays for it would need terabytes
    write_log(tmp_path / "logs", [(meta, df)])
    cfg = load_config(default_config_path("tiny/samples.yaml"), BuildConfig)
    with pytest.raises(DataError, match=r"known-000.parquet: column 'frame' row 7 is 2147483647 .*outside \[0, 299\]"):
        build_samples([tmp_path / "logs"], tmp_path / "samples", cfg, progress=False)
    assert not (tmp_path / "samples").exists()
