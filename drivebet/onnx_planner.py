"""The exported planner through onnxruntime: ``Planner.load(path, backend="onnx")`` or an export folder.

Same interface as the torch ``Planner``: ``.plan(obs, num_samples, greedy, temperature, top_k, seed,
primary_bias) -> Plan``, ``.name``, ``.cfg``, ``.dims``. The graph (``drivebet.export``) does all the
maths; the numpy step here checks the observation against the feature layout, draws the graph's
randomness - ``uniform`` (B, S, Nq) codes by inverse CDF, or a flow kind's start noise (B, S, T, 3) =
temperature * N(0, 1), zeros when greedy - from ``numpy.random.default_rng(seed)`` (the same seed,
the same plans; the draws differ from the torch planner's, whose sampler is torch's), and repeats a
regressor's one plan S times. For a flow kind (DiTFlow, config.json ``graph.flow``) it also runs the
Euler loop over the velocity graph, ``steps`` steps (the export's, or ``overrides`` / ``NAME@STEPS``).

Greedy plans equal the torch planner's to float rounding. The session runs on onnxruntime's CPU
execution provider with ``threads`` intra-op threads (default: torch's current count, as the torch
planner), on CUDA where asked for and present.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivebet.checkpoint import CONFIG_FILE
from drivebet.errors import ConfigError, DataError
from drivebet.export import CONTROLS, FORMAT, GRAPH_FILE, graph_bytes, observation_shapes
from drivebet.io import read_json_object
from drivebet.planner import Plan, check_sampling, checked_observation, with_command
from drivebet.samples import REQUIRED_OBS_KEYS
from drivebet.train_config import RunConfig, run_config

FIXED_SESSIONS = 4     # batch-1 sessions kept, one per sample count S
# observation array -> the dims entry its feature names (config.json ``features``) must count
FEATURE_DIMS = {"ego_history": "history_features", "ego_state": "ego_features", "objects": "object_features",
                "neighbours": "neighbour_features"}


def _providers(device: str) -> list[str]:
    import onnxruntime as ort

    have = ort.get_available_providers()
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device == "cuda" and "CUDAExecutionProvider" not in have:
        raise ConfigError(f"device 'cuda': this onnxruntime has no CUDA execution provider (it has {have})")
    if device not in ("cuda", "auto"):
        raise ConfigError(f"device {device!r}: expected cpu, cuda or auto")
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in have]


class OnnxPlanner:
    """An exported plan graph in an onnxruntime session, with the numpy step around it (module docstring)."""

    def __init__(self, graph: bytes | str, config: dict[str, Any], where: str, device: str = "cpu",
                 threads: int | None = None, greedy_graph: bytes | str | None = None,
                 flow_graphs: dict[str, bytes | str] | None = None, steps: int | None = None):
        self.config = config
        self.name: str = config["model"]
        try:
            self.cfg = run_config(config["run"], config.get("run_version", 1))
        except ConfigError as e:
            raise DataError(f"{where}: {e}") from None
        self.dims: dict[str, int] = config["dims"]
        self.graph, self.where = graph, where
        self.threads = int(threads or torch.get_num_threads())
        self.providers = _providers(device)
        self.device = "cuda" if self.providers[0].startswith("CUDA") else "cpu"
        self.session = self._session_for({})
        self._fixed: dict[int, Any] = {}       # samples S -> a session with batch 1 and S samples fixed
        self.inputs = {i.name: i for i in self.session.get_inputs()}
        self.outputs = [o.name for o in self.session.get_outputs()]
        check_graph(config, self.inputs, where)
        self.plan_outputs = [k for k in ("trajectories", "codes", "probs") if k in self.outputs]
        self.greedy = None if greedy_graph is None else self._greedy_session(greedy_graph)
        self.flow = None if flow_graphs is None else self._flow_sessions(flow_graphs)
        self.steps = None if self.flow is None else int(config["graph"]["flow"]["steps"] if steps is None else steps)

    def _session_for(self, fixed: dict[str, int], graph: bytes | str | None = None, name: str = GRAPH_FILE) -> Any:
        """An onnxruntime session of the graph (or of ``graph``, the file ``name``), with the dynamic axes in
        ``fixed`` (name -> size) set."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        for axis, size in fixed.items():
            opts.add_free_dimension_override_by_name(axis, size)
        try:
            return ort.InferenceSession(self.graph if graph is None else graph, sess_options=opts,
                                        providers=self.providers)
        except Exception as e:  # onnxruntime raises its own exception types for unreadable graphs
            raise DataError(f"{self.where}: {name} unreadable (truncated or corrupt): "
                            f"{str(e).strip().splitlines()[0]}") from None

    def _greedy_session(self, graph: bytes | str) -> tuple[Any, list[tuple[str, tuple, np.dtype]], list[str]]:
        """The batch-1 greedy graph's session (``drivebet.export_greedy``), its observation inputs (name, the
        graph's fixed shape, dtype) and its outputs; DataError naming the config.json field it does not match.
        Keeps the zero ``primary_bias``."""
        entry = self.config["graph"]["greedy"]
        session = self._session_for({}, graph, str(entry.get("file", "the greedy graph")))
        have = [i.name for i in session.get_inputs()]
        want = [k for k in entry.get("inputs", []) if k != "primary_bias"]
        if sorted(have) != sorted([*want, "primary_bias"]) or any(k not in self.config["graph"]["inputs"] for k in want):
            raise DataError(f"{self.where}: field 'graph.greedy.inputs' is {entry.get('inputs')} but "
                            f"{entry.get('file')} reads {have}")
        shapes = {i.name: tuple(i.shape) for i in session.get_inputs()}
        inputs = [(k, shapes[k], np.dtype(self.config["graph"]["inputs"][k]["dtype"])) for k in want]
        self._no_bias = np.zeros(shapes["primary_bias"], np.float32)
        self._no_bias.flags.writeable = False
        return session, inputs, [o.name for o in session.get_outputs()]

    def _flow_sessions(self, graphs: dict[str, bytes | str]) -> dict[str, Any]:
        """A flow kind's velocity and decode sessions (``velocity``, ``decode``; ``velocity1``: the velocity graph
        with N = 1 fixed, the closed loop's greedy call) and the decode graph's inputs; DataError naming the
        config.json field a graph does not match."""
        entry = self.config["graph"]["flow"]
        out = {"velocity": self._session_for({}, graphs["velocity"], entry["velocity"]),
               "velocity1": self._session_for({"n": 1}, graphs["velocity"], entry["velocity"]),
               "decode": self._session_for({}, graphs["decode"], entry["decode"])}
        have = {"velocity": ["x", "t", "cond"], "decode": entry.get("decode_inputs")}
        for key in ("velocity", "decode"):
            names = [i.name for i in out[key].get_inputs()]
            if names != have[key]:
                raise DataError(f"{self.where}: field 'graph.flow.{key}': {entry[key]} reads {names}, "
                                f"expected {have[key]}")
        return out

    def _plan_flow(self, feed: dict[str, np.ndarray], ego_state: np.ndarray, num_samples: int,
                   rng: np.random.Generator | None, temperature: float) -> Plan:
        """Encode, ``self.steps`` Euler steps of the velocity graph from x0 (zeros when ``rng`` is None, else
        temperature * N(0, 1)), decode to the ego frame."""
        (cond,) = self.session.run(["cond"], feed)
        b, shape = cond.shape[0], self.config["graph"]["flow"]["shape"]
        n = b * num_samples
        x = np.zeros((n, *shape), np.float32) if rng is None else \
            rng.standard_normal((n, *shape), dtype=np.float32) * np.float32(temperature)
        cond = np.repeat(cond, num_samples, axis=0)
        session, dt = self.flow["velocity1" if n == 1 else "velocity"], 1.0 / self.steps
        for i in range(self.steps):
            v = session.run(["velocity"], {"x": x, "t": np.full(n, i * dt, np.float32), "cond": cond})[0]
            x = x + np.float32(dt) * v
        decode = {"chunks": x.reshape(b, num_samples, *shape), "ego_state": np.asarray(ego_state, np.float32)}
        (traj,) = self.flow["decode"].run(["trajectories"], {k: decode[k] for k in
                                                             self.config["graph"]["flow"]["decode_inputs"]})
        return Plan(trajectories=np.asarray(traj, np.float32), codes=None, probs=None)

    def session_for(self, b: int, s: int) -> Any:
        """The session a (B, S) call runs in: at B = 1 (the closed loop's call) one with the batch and sample
        axes fixed, made on first use (onnxruntime then folds the graph's shape arithmetic away: about a
        quarter of a batch-1 plan's time), for up to ``FIXED_SESSIONS`` values of S; else the dynamic one."""
        if b != 1:
            return self.session
        if s not in self._fixed and len(self._fixed) < FIXED_SESSIONS:
            self._fixed[s] = self._session_for({"batch": 1, "samples": s})
        return self._fixed.get(s, self.session)

    @classmethod
    def load(cls, folder: str | Path, device: str = "cpu", threads: int | None = None,
             overrides: dict[str, Any] | None = None) -> OnnxPlanner:
        """Read an export folder (``config.json`` + ``model.onnx``, a flow kind's ``velocity.onnx`` and
        ``decode.onnx``); DataError naming a missing or damaged file, or the config.json field the graph does not
        match. ``overrides``: ``{"<kind>.steps": N}``, a flow kind's integration steps instead of the export's;
        any other override is a ConfigError (an export's graphs are fixed)."""
        folder = Path(folder)
        cpath, gpath = folder / CONFIG_FILE, folder / GRAPH_FILE
        for p in (cpath, gpath):
            if not p.is_file():
                raise DataError(f"{p}: missing (not a drivebet export folder)")
        config = read_json_object(cpath)
        if config.get("format") != FORMAT:
            raise DataError(f"{cpath}: field 'format' is {config.get('format')!r}, expected {FORMAT!r}")
        for key in ("model", "run", "dims", "features", "graph"):
            if key not in config:
                raise DataError(f"{cpath}: missing field '{key}'")
        greedy = config["graph"].get("greedy")
        if greedy is not None and not (folder / str(greedy.get("file"))).is_file():
            raise DataError(f"{folder / str(greedy.get('file'))}: missing (config.json's 'graph.greedy' names it)")
        flow = config["graph"].get("flow")
        if flow is not None:
            for key in ("velocity", "decode"):
                if not (folder / str(flow.get(key))).is_file():
                    raise DataError(f"{folder / str(flow.get(key))}: missing (config.json's 'graph.flow.{key}' "
                                    f"names it)")
            flow = {key: str(folder / flow[key]) for key in ("velocity", "decode")}
        return cls(str(gpath), config, str(cpath), device, threads,
                   None if greedy is None else str(folder / greedy["file"]), flow, override_steps(config, overrides, folder))

    @classmethod
    def from_model(cls, model: torch.nn.Module, header: dict[str, Any], cfg: RunConfig, stats: dict[str, Any],
                   where: str, device: str = "cpu", threads: int | None = None) -> OnnxPlanner:
        """Export a loaded run (``load_model``'s values) in memory and plan with it: no file is written."""
        from drivebet.export import export_header

        files, graph = graph_bytes(model, header, cfg, stats, where)
        flow = graph.get("flow")
        return cls(files[GRAPH_FILE], export_header(dict(header, model=cfg.model), stats, graph, None), where,
                   device, threads, files.get(graph.get("greedy", {}).get("file", "")),
                   None if flow is None else {key: files[flow[key]] for key in ("velocity", "decode")})

    def plan(self, obs: dict[str, np.ndarray], num_samples: int = 1, greedy: bool = False,
             temperature: float = 1.0, top_k: int | None = None, seed: int | None = None,
             primary_bias: np.ndarray | None = None, command: Any = None) -> Plan:
        """Plan S trajectories for each of B observations in one session run (``Planner.plan``'s arguments
        and result; sampled codes are drawn with ``numpy.random.default_rng(seed)``)."""
        check_sampling(num_samples, temperature, top_k)
        obs = with_command(obs, command, self.cfg.encoder.commands)
        if greedy and self.greedy is not None:
            feed = self._greedy_feed(obs, primary_bias)
            if feed is not None:
                return self._run_greedy(feed, num_samples)
        obs = checked_observation(obs, self.dims)
        b = obs["ego_state"].shape[0]
        if b == 1 and greedy and self.greedy is not None:
            feed = {k: np.asarray(obs[k], dtype) for k, _, dtype in self.greedy[1]}
            return self._run_greedy(feed | {"primary_bias": self._greedy_bias(primary_bias)}, num_samples)
        feed = {k: np.asarray(obs[k], self.config["graph"]["inputs"][k]["dtype"]) for k in self.config["graph"]["inputs"]}
        if primary_bias is not None and "primary_bias" not in self.inputs:
            raise ConfigError(f"primary_bias: only VQ-BeT has primary codes, not {self.name!r}")
        rng = None if greedy else np.random.default_rng(seed)
        if self.flow is not None:
            return self._plan_flow(feed, obs["ego_state"], num_samples, rng, temperature)
        for name, spec in self.config["graph"]["controls"].items():
            shape = [b if d == "batch" else num_samples if d == "samples" else int(d) for d in spec["shape"]]
            feed[name] = self._control(name, shape, rng, greedy, temperature, top_k, primary_bias)
        session = self.session_for(b, num_samples)
        out = dict(zip(self.plan_outputs, session.run(self.plan_outputs, feed), strict=True))
        traj = out["trajectories"]
        if traj.shape[1] != num_samples:                                       # a regressor's one plan
            traj = np.repeat(traj, num_samples, axis=1)
        return Plan(trajectories=np.asarray(traj, np.float32),
                    codes=None if "codes" not in out else out["codes"].astype(np.int64),
                    probs=None if "probs" not in out else out["probs"].astype(np.float32))

    def _greedy_feed(self, obs: dict[str, np.ndarray], primary_bias: np.ndarray | None) -> dict[str, Any] | None:
        """The greedy graph's feed when ``obs`` holds every required array and those the graph reads have exactly
        its (batch-1) shapes and dtypes - then ``checked_observation`` has nothing to refuse or convert, and the
        hot path skips it; else None (the caller checks and converts)."""
        if any(k not in obs for k in REQUIRED_OBS_KEYS):
            return None
        feed = {}
        for key, shape, dtype in self.greedy[1]:
            a = obs.get(key)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype:
                return None
            feed[key] = a
        feed["primary_bias"] = self._greedy_bias(primary_bias)
        return feed

    def _greedy_bias(self, primary_bias: np.ndarray | None) -> np.ndarray:
        """The greedy graph's ``primary_bias`` input (1, K): zeros (one read-only array) or the caller's."""
        if primary_bias is None:
            return self._no_bias
        return self._control("primary_bias", list(self._no_bias.shape), None, True, 1.0, None, primary_bias)

    def _run_greedy(self, feed: dict[str, np.ndarray], num_samples: int) -> Plan:
        """A batch-1 greedy plan in one run of the greedy graph (S greedy plans are S copies of it)."""
        session, _, outputs = self.greedy
        traj, codes, probs = session.run(outputs, feed)
        if num_samples > 1:
            traj, codes, probs = (np.repeat(a, num_samples, axis=1) for a in (traj, codes, probs))
        return Plan(trajectories=traj, codes=codes, probs=probs)

    def _control(self, name: str, shape: list[int], rng: np.random.Generator | None, greedy: bool,
                 temperature: float, top_k: int | None, primary_bias: np.ndarray | None) -> np.ndarray:
        if name == "uniform":
            return np.zeros(shape, np.float32) if rng is None else rng.random(shape, dtype=np.float32)
        if name == "primary_bias":
            if primary_bias is None:
                return np.zeros(shape, np.float32)
            bias = np.asarray(primary_bias, np.float32)
            if list(bias.shape) != shape:
                raise DataError(f"primary_bias: shape {list(bias.shape)}, expected {shape} (B, K)")
            return bias
        if name == "temperature":
            return np.array(temperature, np.float32)
        if name == "top_k":
            k = int(self.config["graph"].get("choices", 1))
            return np.array(k if top_k is None else min(int(top_k), k), np.int64)
        if name == "greedy":
            return np.array(bool(greedy))
        raise DataError(f"graph input '{name}': not a control this planner knows ({sorted(CONTROLS)})")


def override_steps(config: dict[str, Any], overrides: dict[str, Any] | None, folder: str | Path) -> int | None:
    """The integration steps ``overrides`` set on the export of config.json ``config``: ``{"<kind>.steps": N}`` on a
    flow kind's export (``graph.flow``: its ODE loop runs outside the graphs); None without overrides. Any other
    override is a ConfigError naming ``folder``: an export's graphs are fixed."""
    if not overrides:
        return None
    key = f"{config['model']}.steps"
    if set(overrides) != {key} or "flow" not in config["graph"]:
        raise ConfigError(f"{folder}: overrides {sorted(overrides)}: an export's graph is fixed (only a flow "
                          "kind's integration steps may change); export the run again with them")
    steps = overrides[key]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"{folder}: override {key}={steps!r}: must be an integer >= 1")
    return steps


def check_graph(config: dict[str, Any], inputs: dict[str, Any], where: str) -> None:
    """DataError naming the first config.json field that does not describe the graph: a ``dims`` entry whose
    size differs from the graph input's, a ``features`` entry naming another number of columns, a
    ``graph.inputs`` / ``graph.controls`` entry the graph lacks."""
    dims = config["dims"]
    try:
        want = observation_shapes(dims)
    except KeyError as e:
        raise DataError(f"{where}: field 'dims' lacks {e}") from None
    for key, shape in want.items():
        if key not in inputs:
            continue
        have = list(inputs[key].shape)
        for axis, (w, h) in enumerate(zip(shape, have, strict=False)):
            if isinstance(w, int) and w != h:
                field = _dims_field(dims, key, axis, w)
                raise DataError(f"{where}: field '{field}' is {w} but {GRAPH_FILE}'s input '{key}' has "
                                f"{h} on axis {axis}")
        if len(have) != len(shape):
            raise DataError(f"{where}: field 'dims' gives '{key}' {len(shape)} axes, {GRAPH_FILE} {len(have)}")
    for key, field in FEATURE_DIMS.items():
        if key in config["features"] and field in dims and len(config["features"][key]) != dims[field]:
            raise DataError(f"{where}: field 'features.{key}' names {len(config['features'][key])} columns "
                            f"but 'dims.{field}' is {dims[field]}")
    for section in ("inputs", "controls"):
        for key in config["graph"].get(section, {}):
            if key not in inputs:
                raise DataError(f"{where}: field 'graph.{section}.{key}': {GRAPH_FILE} has no such input")
    for key in inputs:
        if key not in config["graph"].get("inputs", {}) and key not in config["graph"].get("controls", {}):
            raise DataError(f"{where}: field 'graph' does not list {GRAPH_FILE}'s input '{key}'")


def _dims_field(dims: dict[str, int], key: str, axis: int, value: int) -> str:
    """The ``dims`` entry that sets axis ``axis`` (of size ``value``) of observation array ``key``."""
    names = {"ego_history": ("history", "history_features"), "ego_history_mask": ("history",),
             "ego_state": ("ego_features",), "objects": ("objects", "object_features"),
             "objects_mask": ("objects",), "lanes_ahead": ("lane_rows", "lane_points"),
             "lanes_ahead_mask": ("lane_rows", "lane_points"),
             "neighbours": ("neighbour_slots", "neighbour_features"), "neighbours_mask": ("neighbour_slots",)}
    fields = names.get(key, ())
    return f"dims.{fields[axis - 1]}" if 0 < axis <= len(fields) else f"dims (for '{key}', {value})"


def verify_export(planner: OnnxPlanner, run: str | Path, batch: int = 64, seed: int = 0,
                  greedy_batch: int = 16) -> dict[str, Any]:
    """Greedy plans of ``planner`` against the torch planner of ``run`` on ``batch`` random observations of the
    run's layout, drawn from its normalisation statistics: the largest waypoint difference (m) and whether the
    codes are all equal; with a greedy graph the same (``greedy_*``) for the first ``greedy_batch`` of them
    planned one at a time (batch 1: that graph's call)."""
    from drivebet.export import example_inputs
    from drivebet.planner import Planner

    torch_planner = Planner.load(run)
    obs = example_inputs(observation_shapes(planner.dims), batch, 1, seed, planner.config["stats"])
    a, b = torch_planner.plan(obs, greedy=True), planner.plan(obs, greedy=True)
    out = {"observations": batch, "max_abs_m": float(np.abs(a.trajectories - b.trajectories).max()),
           "codes_equal": a.codes is None or bool(np.array_equal(a.codes, b.codes))}
    if planner.greedy is not None:                  # batch 1 runs in the greedy graph: each observation alone
        one = [planner.plan({k: v[i:i + 1] for k, v in obs.items()}, greedy=True) for i in range(greedy_batch)]
        out.update(greedy_observations=greedy_batch, greedy_max_abs_m=max(
            float(np.abs(p.trajectories[0] - a.trajectories[i]).max()) for i, p in enumerate(one)),
            greedy_codes_equal=all(np.array_equal(p.codes[0], a.codes[i]) for i, p in enumerate(one)))
    return out

