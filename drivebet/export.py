"""``drivebet export``: a trained run -> one ONNX graph and the ``config.json`` that plans with it alone.

The graph (``model.onnx``) is the whole batched plan of ``Planner.plan``: the observation's
standardisation with the run's statistics, the observation encoder, the kind's network and heads,
the choice of codes, the chunk's decoding and its way back to the ego frame (constant-velocity
residual, lane frame: ``Normalizer.untarget``). Its inputs, batch axis ``batch`` and sample axis
``samples`` dynamic (``graph.inputs`` of config.json lists each with dtype and shape):

- the observation arrays the samples hold, by the same names: ego_history (B, H, Fh) float32,
  ego_history_mask (B, H) bool, ego_state (B, Fe) float32, objects (B, K, Fo) float32, objects_mask
  (B, K) bool, command (B,) int64, and lanes_ahead / neighbours with their masks where the run was
  trained with them (an array the network never reads is not an input, e.g. command when off);
- the kind's controls (its ``export_controls``): ``uniform`` (B, S, Nq) float32 in [0, 1), one draw
  per sample and codebook layer; ``temperature`` () float32; ``top_k`` () int64 in 1..K; ``greedy``
  () bool; ``primary_bias`` (B, K) float32 (VQ-BeT).

Outputs: ``trajectories`` (B, S, T, 3) ego frame x, y (m), yaw (rad) - S = 1 for the MLP, whose one
plan the caller repeats - and, per kind, ``codes`` (B, S, Nq) int64, ``probs`` (B, S),
``code_logits`` (B, S, Nq, K) (each layer's logits given the codes before it) and ``offsets``
(B, S, T, 3) normalised. A code is drawn by inverse CDF from its ``uniform`` (the first code whose
cumulative probability exceeds it; ONNX's Multinomial cannot take a dynamic sample count), so the
numpy step beside the graph (``drivebet.onnx_planner``) only draws the uniforms or the noise from a
numpy Generator seeded by ``seed``. A kind whose ``MODEL_KINDS`` entry does not declare ``exports`` (ARBeT) is
refused with its ``no_export`` reason.

A flow kind (DiTFlow: ``drivebet.model.protocol.FlowExportable``) is three graphs and its ODE loop in numpy
beside them, so that exporting takes seconds, a session builds in under one and the step count is chosen at
plan time (config.json ``graph.flow``): ``model.onnx`` the observation arrays -> ``cond`` (B, D) (the
standardisation and the encoder); ``velocity.onnx`` ``x`` (N, T, 3), ``t`` (N,), ``cond`` (N, D) -> ``velocity``
(N, T, 3); ``decode.onnx`` ``chunks`` (B, S, T, 3) normalised, ``ego_state`` -> ``trajectories``. The loop
(``drivebet.onnx_planner``): x0 = temperature * N(0, 1), zeros when greedy; ``steps`` Euler steps
x <- x + dt * velocity(x, i * dt, cond), dt = 1 / steps, i = 0 .. steps - 1 (float32).

A VQ-BeT export also holds ``greedy.onnx`` (``drivebet.export_greedy``; config.json ``graph.greedy``): the
batch-1 greedy plan alone - the closed loop's call - in about half the nodes, which ``OnnxPlanner`` runs
for every B = 1 greedy plan. The folder is written under a temporary name and renamed when complete; the
same run gives the same bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from drivebet.checkpoint import CONFIG_FILE, WEIGHTS_FILE, load_model
from drivebet.errors import ConfigError
from drivebet.export_greedy import GREEDY_FILE, greedy_graph, supports_greedy
from drivebet.export_greedy import OUTPUTS as GREEDY_OUTPUTS
from drivebet.io import atomic_path, write_json
from drivebet.model import kernels
from drivebet.model.config import CHANNELS
from drivebet.model.registry import MODEL_KINDS
from drivebet.normalize import Normalizer, cv_times, plan_frame
from drivebet.samples import ALL_ARRAYS, OBS_KEYS
from drivebet.train_config import RunConfig

FORMAT = "drivebet-export"
VERSION = 1
GRAPH_FILE = "model.onnx"
VELOCITY_FILE, DECODE_FILE = "velocity.onnx", "decode.onnx"   # a flow kind's other graphs
OPSET = 20  # the newest torch's TorchScript-based exporter writes (onnxruntime 1.31 runs up to 23)
# control -> (dtype, leading axes before the kind's trailing shape)
CONTROLS: dict[str, tuple[str, tuple[str, ...]]] = {
    "uniform": ("float32", ("batch", "samples")),
    "primary_bias": ("float32", ("batch",)),
    "temperature": ("float32", ()),
    "top_k": ("int64", ()),
    "greedy": ("bool", ()),
}


def observation_shapes(dims: dict[str, int]) -> dict[str, list[int | str]]:
    """The observation arrays a model of feature ``dims`` reads, each with its shape (``"batch"`` first)."""
    shapes: dict[str, list[int | str]] = {
        "ego_history": ["batch", dims["history"], dims["history_features"]],
        "ego_history_mask": ["batch", dims["history"]],
        "ego_state": ["batch", dims["ego_features"]],
        "objects": ["batch", dims["objects"], dims["object_features"]],
        "objects_mask": ["batch", dims["objects"]],
        "command": ["batch"],
    }
    if "lane_points" in dims:
        shapes["lanes_ahead"] = ["batch", dims["lane_rows"], dims["lane_points"], 2]
        shapes["lanes_ahead_mask"] = ["batch", dims["lane_rows"], dims["lane_points"]]
    if "neighbour_slots" in dims:
        shapes["neighbours"] = ["batch", dims["neighbour_slots"], dims["neighbour_features"]]
        shapes["neighbours_mask"] = ["batch", dims["neighbour_slots"]]
    return {k: shapes[k] for k in OBS_KEYS if k in shapes}


def control_shapes(model: nn.Module) -> dict[str, list[int | str]]:
    """The kind's controls (``export_controls``), each with its whole shape."""
    return {name: [*CONTROLS[name][1], *trail] for name, trail in model.export_controls().items()}


class PlanGraph(nn.Module):
    """What the ONNX graph computes: raw observation arrays and controls -> ego-frame plans and the kind's
    other outputs (module docstring)."""

    def __init__(self, model: nn.Module, normalizer: Normalizer, obs_keys: list[str], control_keys: list[str]):
        super().__init__()
        self.model, self.normalizer = model, normalizer
        self.obs_keys, self.control_keys = obs_keys, control_keys

    def outputs(self, *inputs: torch.Tensor) -> dict[str, torch.Tensor]:
        """The observation arrays then the controls, in ``obs_keys``, ``control_keys`` order -> the outputs by
        name, ``trajectories`` first."""
        raw = dict(zip(self.obs_keys, inputs[:len(self.obs_keys)], strict=True))
        controls = dict(zip(self.control_keys, inputs[len(self.obs_keys):], strict=True))
        out = self.model.traced_plan(self.normalizer.observation(raw), **controls)
        return {"trajectories": self.normalizer.untarget(out.pop("chunks"), raw["ego_state"]), **out}

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.outputs(*inputs).values())


class EncodeGraph(nn.Module):
    """A flow kind's ``model.onnx``: raw observation arrays (``obs_keys`` order) -> ``cond`` (B, D)."""

    def __init__(self, model: nn.Module, normalizer: Normalizer, obs_keys: list[str]):
        super().__init__()
        self.model, self.normalizer, self.obs_keys = model, normalizer, obs_keys

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.model.encode(self.normalizer.observation(dict(zip(self.obs_keys, inputs, strict=True))))


class VelocityGraph(nn.Module):
    """A flow kind's ``velocity.onnx``: x (N, T, 3), t (N,), cond (N, D) -> velocity (N, T, 3)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.model.velocity(x, t, cond)


class DecodeGraph(nn.Module):
    """A flow kind's ``decode.onnx``: normalised chunks (B, S, T, 3), ego_state (B, Fe) -> ego-frame plans."""

    def __init__(self, normalizer: Normalizer):
        super().__init__()
        self.normalizer = normalizer

    def forward(self, chunks: torch.Tensor, ego_state: torch.Tensor) -> torch.Tensor:
        return self.normalizer.untarget(chunks, ego_state)


def example_inputs(shapes: dict[str, list[int | str]], batch: int = 2, samples: int = 3, seed: int = 0,
                   stats: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Random arrays of the given shapes and their dtypes (masks mostly True): what the graph is traced with
    and checked on. With the run's ``stats`` an observation array is mean + std * N(0, 1), else N(0, 1)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in shapes.items():
        size = [batch if d == "batch" else samples if d == "samples" else int(d) for d in shape]
        dtype = ALL_ARRAYS[name][0] if name in ALL_ARRAYS else CONTROLS[name][0]
        if name == "command":
            out[name] = rng.integers(0, 3, size).astype(np.int64)
        elif name == "top_k":
            out[name] = np.array(2, np.int64)
        elif name == "temperature":
            out[name] = np.array(1.0, np.float32)
        elif dtype == "bool":
            out[name] = (rng.random(size) < 0.8) if size else np.array(False)
        elif name == "uniform":
            out[name] = rng.random(size, dtype=np.float32)
        elif stats is not None and name in stats:
            mean, std = (np.asarray(stats[name][k], np.float32) for k in ("mean", "std"))
            out[name] = (mean + std * rng.normal(0.0, 1.0, size)).astype(np.float32)
        else:
            out[name] = rng.normal(0.0, 1.0, size).astype(np.float32)
    return out


def export_unsupported(cfg: RunConfig) -> str | None:
    """Why a run's model kind cannot be exported (None when its registry entry declares ``exports``)."""
    kind = MODEL_KINDS[cfg.model]
    return None if kind.exports else kind.no_export


def graph_bytes(model: nn.Module, header: dict[str, Any], cfg: RunConfig, stats: dict[str, Any],
                where: str = "run") -> tuple[dict[str, bytes], dict[str, Any]]:
    """The ONNX graphs of a loaded run (``load_model``'s four values), file name -> bytes (``model.onnx``, and
    for VQ-BeT the batch-1 greedy ``greedy.onnx``: ``drivebet.export_greedy``), and the ``graph`` entry of
    the export's config.json (file, opset, inputs, controls, outputs, ``choices``: K of the codes drawn,
    ``greedy``: the greedy graph's file, inputs and outputs). A kind that cannot be exported is a ConfigError
    naming ``where`` and saying why."""
    dims = header["dims"]
    reason = export_unsupported(cfg)
    if reason is not None:
        raise ConfigError(f"{where}: model {cfg.model!r} cannot be exported to ONNX: {reason}")
    model = model.eval()
    normalizer = Normalizer(stats, cv_times(cfg, dims, header.get("observation")), plan_frame(cfg))
    obs_shapes = observation_shapes(dims)
    if MODEL_KINDS[cfg.model].flow_export:
        return flow_graphs(model, normalizer, obs_shapes, stats)
    ctl_shapes = control_shapes(model)
    graph = PlanGraph(model, normalizer, list(obs_shapes), list(ctl_shapes))
    example = example_inputs({**obs_shapes, **ctl_shapes})
    args = tuple(torch.from_numpy(example[k]) for k in (*obs_shapes, *ctl_shapes))
    with torch.no_grad(), kernels.only(()):
        traced = graph.outputs(*args)
    outputs = list(traced)
    names = {**obs_shapes, **ctl_shapes}
    axes = {**dynamic_axes(names), **{k: {0: "batch", 1: "samples"} for k in outputs}}
    data = onnx_bytes(graph, args, list(names), outputs, axes)
    kept = graph_input_names(data)                       # the exporter drops inputs the network never reads
    entry = {
        "file": GRAPH_FILE, "opset": OPSET,
        "inputs": {k: {"dtype": _dtype(k), "shape": v} for k, v in obs_shapes.items() if k in kept},
        "controls": {k: {"dtype": CONTROLS[k][0], "shape": v} for k, v in ctl_shapes.items() if k in kept},
        "outputs": outputs,
    }
    if "code_logits" in traced:
        entry["choices"] = int(traced["code_logits"].shape[-1])   # K: the codes (bins) a layer picks from
    files = {GRAPH_FILE: data}
    if supports_greedy(model):
        one = example_inputs({k: obs_shapes[k] for k in entry["inputs"]}, batch=1, stats=stats)
        files[GREEDY_FILE] = greedy_graph(model, normalizer, dims, {k: torch.from_numpy(v) for k, v in one.items()})
        entry["greedy"] = {"file": GREEDY_FILE, "inputs": graph_input_names(files[GREEDY_FILE]),
                           "outputs": list(GREEDY_OUTPUTS)}
    return files, entry


def dynamic_axes(shapes: dict[str, list[int | str]]) -> dict[str, dict[int, str]]:
    """Input name -> {axis: name} of every named (dynamic) axis of its shape (``"batch"``, ``"samples"``)."""
    return {k: {i: d for i, d in enumerate(shape) if isinstance(d, str)} for k, shape in shapes.items()}


def onnx_bytes(module: nn.Module, args: tuple[torch.Tensor, ...], inputs: list[str], outputs: list[str],
               axes: dict[str, dict[int, str]]) -> bytes:
    """``module`` traced on ``args`` into a serialised ONNX graph (opset ``OPSET``) with these input and output
    names and dynamic axes; the C kernels off (they are ctypes calls, not torch operators)."""
    buf = io.BytesIO()
    with torch.no_grad(), kernels.only(()), warnings.catch_warnings():
        # the trace fixes the model's static sizes (token count, widths), as meant; BeT's bin index is never negative
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", "Exporting aten::index operator")
        torch.onnx.export(module, args, buf, input_names=inputs, output_names=outputs, dynamic_axes=axes,
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)
    return buf.getvalue()


def flow_graphs(model: nn.Module, normalizer: Normalizer, obs_shapes: dict[str, list[int | str]],
                stats: dict[str, Any]) -> tuple[dict[str, bytes], dict[str, Any]]:
    """A flow kind's three graphs (module docstring) and its config.json ``graph`` entry: ``inputs`` the
    observation arrays ``model.onnx`` reads, no ``controls``, ``flow``: the other two files, the run's
    ``steps``, the chunk's ``shape`` (T, 3) and ``decode_inputs``."""
    example = example_inputs(obs_shapes, stats=stats)
    args = tuple(torch.from_numpy(example[k]) for k in obs_shapes)
    encode = EncodeGraph(model, normalizer, list(obs_shapes))
    with torch.no_grad(), kernels.only(()):
        cond = encode(*args)
    files = {GRAPH_FILE: onnx_bytes(encode, args, list(obs_shapes), ["cond"],
                                    {**dynamic_axes(obs_shapes), "cond": {0: "batch"}})}
    n, shape = 2 * cond.shape[0], (model.horizon, CHANNELS)
    x, t = torch.randn(n, *shape, generator=torch.Generator().manual_seed(0)), torch.linspace(0.1, 0.9, n)
    files[VELOCITY_FILE] = onnx_bytes(VelocityGraph(model), (x, t, cond.repeat(2, 1)), ["x", "t", "cond"],
                                      ["velocity"], {k: {0: "n"} for k in ("x", "t", "cond", "velocity")})
    chunks = x.view(cond.shape[0], 2, *shape)
    files[DECODE_FILE] = onnx_bytes(DecodeGraph(normalizer), (chunks, args[list(obs_shapes).index("ego_state")]),
                                    ["chunks", "ego_state"], ["trajectories"],
                                    {"chunks": {0: "batch", 1: "samples"}, "ego_state": {0: "batch"},
                                     "trajectories": {0: "batch", 1: "samples"}})
    kept = graph_input_names(files[GRAPH_FILE])
    entry = {"file": GRAPH_FILE, "opset": OPSET,
             "inputs": {k: {"dtype": _dtype(k), "shape": v} for k, v in obs_shapes.items() if k in kept},
             "controls": {}, "outputs": ["cond"],
             "flow": {"velocity": VELOCITY_FILE, "decode": DECODE_FILE, "steps": int(model.steps),
                      "shape": list(shape), "decode_inputs": graph_input_names(files[DECODE_FILE])}}
    return files, entry


def graph_input_names(data: bytes) -> list[str]:
    """The input names of a serialised ONNX graph."""
    import onnx

    return [i.name for i in onnx.load_model_from_string(data).graph.input]


def _dtype(name: str) -> str:
    return ALL_ARRAYS[name][0]


def export_header(header: dict[str, Any], stats: dict[str, Any], graph: dict[str, Any],
                  weights_sha256: str | None) -> dict[str, Any]:
    """The export's config.json: the run's model kind, RunConfig (``run``, of format ``run_version``: ``header``'s
    ``version``), feature dims and names, observation config and
    normalisation statistics (also in the graph), and the graph's ``graph`` entry."""
    out = {"format": FORMAT, "version": VERSION, "model": header["model"], "run": header["run"],
           "run_version": header["version"],
           "dims": header["dims"], "features": header["features"], "stats": stats, "graph": graph}
    if "observation" in header:
        out["observation"] = header["observation"]
    if weights_sha256 is not None:
        out["weights_sha256"] = weights_sha256
    return out


def export_run(run: str | Path, out: str | Path, fmt: str = "onnx") -> dict[str, Any]:
    """Export the run folder ``run`` into the folder ``out`` (``model.onnx`` + ``config.json``); returns the
    config.json content. An incomplete run folder is a DataError naming its missing or damaged file, a kind
    that cannot be exported a ConfigError saying why."""
    if fmt != "onnx":
        raise ConfigError(f"--format {fmt!r}: only 'onnx' is written")
    run = Path(run)
    model, header, cfg, stats = load_model(run)
    files, graph = graph_bytes(model, header, cfg, stats, str(run / CONFIG_FILE))
    config = export_header(header, stats, graph, hashlib.sha256((run / WEIGHTS_FILE).read_bytes()).hexdigest())
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        write_json(tmp / CONFIG_FILE, config)
    return config


def is_export(folder: str | Path) -> bool:
    """Whether ``folder`` is an export folder (it holds ``model.onnx``; a run folder never does), valid or not."""
    return (Path(folder) / GRAPH_FILE).is_file()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, help="trained run folder (config.json, stats.json, model.safetensors)")
    parser.add_argument("--out", required=True, help="export folder to write (model.onnx + config.json)")
    parser.add_argument("--format", default="onnx", choices=["onnx"], help="export format (default onnx)")


def run(args: argparse.Namespace) -> int:
    config = export_run(args.run, args.out, args.format)
    from drivebet.onnx_planner import OnnxPlanner, verify_export

    worst = verify_export(OnnxPlanner.load(args.out), args.run)
    graph = config["graph"]
    print(f"exported {config['model']} run {args.run} -> {Path(args.out) / GRAPH_FILE} (opset {graph['opset']}; "
          f"inputs {', '.join([*graph['inputs'], *graph['controls']])}; outputs {', '.join(graph['outputs'])})")
    print(f"checked against torch on {worst['observations']} random observations: greedy plans max |d| "
          f"{worst['max_abs_m']:.2e} m, codes equal: {worst['codes_equal']}")
    if "greedy" in graph:
        print(f"batch-1 greedy graph {graph['greedy']['file']} on {worst['greedy_observations']} of them, one at a "
              f"time: max |d| {worst['greedy_max_abs_m']:.2e} m, codes equal: {worst['greedy_codes_equal']}")
    return 0
