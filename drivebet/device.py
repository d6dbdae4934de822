"""Which torch device a job runs on, and with which mixed precision there.

``train.device`` and ``Planner.load(run, device=...)`` take ``auto`` (CUDA when torch sees a
GPU, else the CPU), ``cpu`` or ``cuda``; a data-parallel process takes the GPU of its local
rank. ``train.precision`` on the CPU: ``auto`` = bf16 autocast where the CPU multiplies bf16
matrices in hardware, else fp32 (``drivebet.cpu``); on CUDA: ``auto`` = bf16 autocast where the
GPU supports it (Ampere and later), else fp16 autocast with a gradient scaler.

Weights and training state are always saved as CPU tensors (``to_cpu``), so a run trained on a
GPU loads anywhere.
"""

from __future__ import annotations

from typing import Any

import torch

from drivebet.cpu import resolve_precision as cpu_precision
from drivebet.errors import ConfigError

DEVICES = ("auto", "cpu", "cuda")
AUTOCAST_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(setting: str, field: str = "train.device", index: int = 0) -> torch.device:
    """``auto`` / ``cpu`` / ``cuda`` -> the torch device (``cuda:index`` for CUDA).

    ConfigError naming ``field`` for another value, for ``cuda`` where torch sees no GPU, and
    for a GPU index beyond the visible ones."""
    if setting not in DEVICES:
        raise ConfigError(f"{field}: {setting!r} is not one of {list(DEVICES)}")
    if setting == "auto":
        setting = "cuda" if torch.cuda.is_available() else "cpu"
    if setting == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(f"{field}: cuda, but torch {torch.__version__} sees no CUDA GPU "
                          f"(torch.cuda.is_available() is False); use cpu or auto")
    count = torch.cuda.device_count()
    if index >= count:
        raise ConfigError(f"{field}: process {index} needs GPU {index}, but {count} are visible "
                          f"(start at most {count} processes per node)")
    return torch.device("cuda", index)


def resolve_precision(setting: str, device: torch.device) -> str:
    """``train.precision`` (auto, fp32, bf16, fp16) on ``device`` -> ``"fp32"``, ``"bf16"`` or ``"fp16"``."""
    if device.type != "cuda":
        if setting == "fp16":
            raise ConfigError("train.precision: fp16 needs train.device cuda (on the CPU use bf16, fp32 or auto)")
        return cpu_precision(setting)
    bf16 = torch.cuda.is_bf16_supported()
    if setting == "auto":
        return "bf16" if bf16 else "fp16"
    if setting == "bf16" and not bf16:
        raise ConfigError(f"train.precision: bf16, but {torch.cuda.get_device_name(device)} has no bf16 support "
                          f"(use fp16 or auto)")
    return setting


def autocast(device: torch.device, precision: str) -> torch.autocast:
    """The autocast context of ``precision`` on ``device`` (disabled for fp32)."""
    return torch.autocast(device.type, dtype=AUTOCAST_DTYPES.get(precision, torch.bfloat16),
                          enabled=precision != "fp32")


def to_cpu(obj: Any) -> Any:
    """``obj`` with every tensor (in nested dicts, lists and tuples) copied to the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj
