"""Which train samples a step draws: the epoch's pool (every sample once, some sources and closing-leader
samples several times) and each step's batch of it, a pure function of (seed, stage, step)."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from drivebet.errors import ConfigError
from drivebet.observation import NEIGHBOUR_SLOTS

CLOSING_MIN_MPS = 0.5  # m/s: a leader closing in slower than this is no closing leader
REFUSED_MAX_OFFSET_M = 1.5  # m: a told-left / right target whose 6 s point lies this near the ego lane's centre line
                            # kept its lane (a lane change ends one lane width, 3.5 - 4 m, off it)
COMMAND_STREAM = 7     # the command-dropout draws' own stream, apart from the batches' permutations
REFUSED_STREAM = 8     # the refused-keep draws' own stream (train.refused_keep)
BLOCKED_STREAM = 9     # the blocked-told draws' own stream (train.blocked_told)
BLOCKED_GAP_M = 2.0    # m: a car in the lane beside with a bumper gap below this (negative: the boxes overlap) ...
BLOCKED_CLOSING_MPS = 1.0  # ... and closing slower than this either way stays beside the ego for seconds (at 1 m/s
                           # a 5 m car alongside takes ~7 s to clear): that lane is blocked
_KEPT_ARRAYS = ("target", "target_mask", "lanes_ahead", "lanes_ahead_mask")   # what ``kept_lane`` reads
_NEIGHBOUR_ARRAYS = ("neighbours", "neighbours_mask")                           # what ``closing_leader`` reads


def closing_leader(neighbours: np.ndarray, mask: np.ndarray, ttc_s: float) -> np.ndarray:
    """(B,) bool: the in-lane leader (``NEIGHBOUR_SLOTS`` slot ego_ahead) is present and closes in at more
    than ``CLOSING_MIN_MPS`` with gap / closing speed < ``ttc_s`` (a gap <= 0 counts: the boxes overlap)."""
    slot = NEIGHBOUR_SLOTS.index("ego_ahead")
    gap, closing = neighbours[:, slot, 0].astype(np.float64), neighbours[:, slot, 1].astype(np.float64)
    return mask[:, slot] & (closing > CLOSING_MIN_MPS) & (gap < ttc_s * closing)


def closing_repeats(arrays: dict[str, np.ndarray], times: int, ttc_s: float, where: str,
                    kept: bool = False) -> np.ndarray | None:
    """Per-sample draw counts from ``train.repeat_closing`` (None when 1: every sample once); ``kept``
    (``train.closing_kept``): only the closing-leader samples told keep (``command`` 0) whose target keeps the
    lane (``kept_lane``) - the expert braked behind the leader - are repeated."""
    if times == 1:
        return None
    need, build = _NEIGHBOUR_ARRAYS, "observation.neighbours: true"
    if kept:
        need, build = need + ("command",) + _KEPT_ARRAYS, build + " and observation.lanes_ahead: true"
    require_arrays(arrays, need, where, "train.repeat_closing", build)
    closing = closing_leader(arrays["neighbours"], arrays["neighbours_mask"], ttc_s)
    if kept:
        closing = kept_where(arrays, closing & (np.asarray(arrays["command"]) == 0))
    return np.where(closing, times, 1)


def braking_repeats(arrays: dict[str, np.ndarray], times: int, braking_m: float, waypoint_s: np.ndarray,
                    where: str) -> np.ndarray | None:
    """Per-sample stage-1 draw counts from ``train.rvq_repeat_braking`` (None when 1: every sample once): a
    sample whose target's last valid waypoint (at ``waypoint_s`` (T,) s) lies more than ``braking_m`` behind
    constant velocity, ``ego_state`` speed x that time, is drawn ``times`` times; a sample with no valid
    waypoint once."""
    if times == 1:
        return None
    require_arrays(arrays, ("target", "target_mask", "ego_state"), where, "train.rvq_repeat_braking",
                   "the default observation")
    mask = np.asarray(arrays["target_mask"], dtype=bool)
    last = mask.shape[1] - 1 - np.argmax(mask[:, ::-1], axis=1)
    ahead = np.asarray(arrays["target"][np.arange(len(mask)), last, 0], dtype=np.float64)
    speed = np.asarray(arrays["ego_state"][:, 0], dtype=np.float64)
    short = speed * np.asarray(waypoint_s, dtype=np.float64)[last] - ahead
    return np.where(mask.any(axis=1) & (short > braking_m), times, 1)


def require_arrays(arrays: dict[str, np.ndarray], keys: tuple[str, ...], where: str, option: str, build: str) -> None:
    """A ConfigError naming ``option`` (the setting that needs them) and the first of ``keys`` the samples at
    ``where`` lack, with the ``build`` settings that write it."""
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ConfigError(f"{option}: {where} has no {missing[0]} array (build the samples with {build})")


def kept_where(arrays: dict[str, np.ndarray], candidates: np.ndarray) -> np.ndarray:
    """(B,) bool: the ``candidates`` (B,) whose target keeps the ego's lane (``kept_lane``, run on them only)."""
    rows = np.flatnonzero(candidates)
    out = np.zeros(len(candidates), bool)
    out[rows] = kept_lane(arrays, rows)
    return out


def refused_command(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) bool: the sample is told left / right (``command`` 1 / 2) and its target keeps the ego's lane - a
    refused-wish command (``data build``'s ``refused_wish_commands``: "told to change, the lane is blocked, so
    keep"). Kept: ``kept_lane``."""
    return kept_where(arrays, np.asarray(arrays["command"]) != 0)


def kept_lane(arrays: dict[str, np.ndarray], rows: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: the target of each sample ``rows`` keeps the ego's lane - its last valid waypoint lies
    within ``REFUSED_MAX_OFFSET_M`` of the ego lane's centre line ahead (``lanes_ahead`` slot 0, from the ego's own
    position, segments between valid points only)."""
    if len(rows) == 0:
        return np.zeros(0, bool)
    target = np.asarray(arrays["target"][rows], np.float64)
    tmask = np.asarray(arrays["target_mask"][rows], bool)
    last = target[np.arange(len(rows)), np.where(tmask.any(1), tmask.shape[1] - 1 - np.argmax(tmask[:, ::-1], 1), 0),
                  :2]
    ahead = np.asarray(arrays["lanes_ahead"][rows, 0], np.float64)
    amask = np.asarray(arrays["lanes_ahead_mask"][rows, 0], bool)
    pts = np.concatenate([np.zeros((len(rows), 1, 2)), ahead], 1)
    valid = np.concatenate([np.ones((len(rows), 1), bool), amask], 1)
    a, ab = pts[:, :-1], pts[:, 1:] - pts[:, :-1]
    u = np.clip(((last[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0.0, 1.0)
    dist = np.linalg.norm(last[:, None] - (a + u[..., None] * ab), axis=-1)
    dist[~(valid[:, :-1] & valid[:, 1:])] = np.inf
    return tmask.any(1) & (dist.min(1) <= REFUSED_MAX_OFFSET_M)


def blocked_sides(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) int8: 1 / 2 / 3 where a keep sample (``command`` 0, its target keeps the lane: ``kept_lane``) has the
    lane to its left / right / both blocked - the nearest observed car ahead or behind in it (``neighbours`` slots
    left / right ahead / behind) within ``BLOCKED_GAP_M`` bumper to bumper and closing slower than
    ``BLOCKED_CLOSING_MPS`` either way: a car alongside that stays there. 0 elsewhere. Told to change into such a
    lane the answer is the keep target the sample has (``train.blocked_told``)."""
    command = np.asarray(arrays["command"])
    nb = np.asarray(arrays["neighbours"][:, :, :2], np.float64)
    mask = np.asarray(arrays["neighbours_mask"], bool)
    beside = mask & (nb[..., 0] < BLOCKED_GAP_M) & (np.abs(nb[..., 1]) < BLOCKED_CLOSING_MPS)    # (B, 6)
    slot = {name: i for i, name in enumerate(NEIGHBOUR_SLOTS)}
    left = beside[:, slot["left_ahead"]] | beside[:, slot["left_behind"]]
    right = beside[:, slot["right_ahead"]] | beside[:, slot["right_behind"]]
    sides = (left * 1 + right * 2).astype(np.int8)
    return np.where(kept_where(arrays, (command == 0) & (sides > 0)), sides, 0).astype(np.int8)


def blocked_samples(arrays: dict[str, np.ndarray], where: str, option: str) -> np.ndarray:
    """``blocked_sides`` of a split, or a ConfigError naming ``option`` (the setting that needs it) and the first
    array the samples at ``where`` lack."""
    require_arrays(arrays, ("command",) + _KEPT_ARRAYS + _NEIGHBOUR_ARRAYS, where, option,
                   "observation.lanes_ahead: true and observation.neighbours: true")
    return blocked_sides(arrays)


def blocked_tells(seed: int, step: int, sides: np.ndarray, rate: float) -> np.ndarray | None:
    """(batch,) int64: the command each of stage-2 ``step``'s batch positions trains under instead of its keep, 1
    left / 2 right, 0 to leave it: a blocked keep sample (``sides``, its ``blocked_sides`` per position) is told
    towards its blocked side with probability ``rate`` (both blocked: either, drawn evenly) - "told to change,
    a car stays alongside in that lane, so keep" from states the expert simply kept its lane in, where a
    refused-wish command (``train.refused_keep``) needs the expert to have wanted the change. A pure function of
    (seed, step); None when ``rate`` is 0 (nothing drawn)."""
    if rate <= 0.0:
        return None
    u = np.random.default_rng([seed, BLOCKED_STREAM, step]).random((2, len(sides)))
    side = np.where(sides == 3, np.where(u[1] < 0.5, 1, 2), sides)
    return np.where((sides > 0) & (u[0] < rate), side, 0).astype(np.int64)


def refused_samples(arrays: dict[str, np.ndarray], where: str, option: str) -> np.ndarray:
    """``refused_command`` of a split, or a ConfigError naming ``option`` (the setting that needs it) and the
    first array the samples at ``where`` lack."""
    require_arrays(arrays, ("command",) + _KEPT_ARRAYS, where, option,
                   "observation.lanes_ahead: true and refused_wish_commands: true")
    return refused_command(arrays)


def refused_repeats(arrays: dict[str, np.ndarray], times: int, where: str,
                    refused: np.ndarray | None = None) -> np.ndarray | None:
    """Per-sample draw counts from ``train.repeat_refused`` (None when 1: every sample once); ``refused``: the
    split's ``refused_samples`` where the caller has them already."""
    if times == 1:
        return None
    if refused is None:
        refused = refused_samples(arrays, where, "train.repeat_refused")
    return np.where(refused, times, 1)


def sample_pool(manifest: dict[str, Any], scene_index: np.ndarray, repeat: dict[str, int], where: str,
                sample_repeats: np.ndarray | None = None) -> np.ndarray:
    """The train-sample indices one epoch draws from: every sample once, those of a scene whose
    source is in ``repeat`` that many times (oversampling a small source such as DAgger labels),
    times ``sample_repeats`` (per sample, e.g. ``closing_repeats``) where given."""
    sources = np.array([s.get("source", "") for s in manifest["scenes"]] or [""])
    unknown = sorted(set(repeat) - set(sources.tolist()))
    if unknown:
        raise ConfigError(f"train.repeat: source {unknown[0]!r} has no scenes in {where} "
                          f"(sources: {', '.join(sorted(set(sources.tolist())))})")
    counts = np.ones(len(scene_index), np.int64)
    for source, times in repeat.items():
        counts[sources[scene_index] == source] = times
    if sample_repeats is not None:
        counts = counts * sample_repeats
    return np.repeat(np.arange(len(scene_index)), counts)


def batch_indices(seed: int, stage: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """The sample indices of ``step`` within ``stage``: epoch-wise permutations, no partial batches."""
    bs = min(batch_size, n)
    per_epoch = n // bs
    epoch, pos = divmod(step, per_epoch)
    return _epoch_permutation(seed, stage, epoch, n)[pos * bs:(pos + 1) * bs].copy()


@functools.lru_cache(maxsize=2)
def _epoch_permutation(seed: int, stage: int, epoch: int, n: int) -> np.ndarray:
    """One epoch's order of the ``n`` samples, drawn once per epoch (each step only slices it: drawing
    a permutation of ~100k samples took ~3.5 ms, a tenth of a stage-2 step). Read-only: shared."""
    perm = np.random.default_rng([seed, stage, epoch]).permutation(n)
    perm.flags.writeable = False
    return perm


def command_drops(seed: int, step: int, batch_size: int, rate: float) -> np.ndarray | None:
    """(batch_size,) bool: which of stage-2 ``step``'s batch positions get the "free" command instead of their
    hindsight one (``train.command_dropout`` = ``rate``), a pure function of (seed, step) as the batches are;
    None when ``rate`` is 0 (nothing dropped, nothing drawn)."""
    if rate <= 0.0:
        return None
    return np.random.default_rng([seed, COMMAND_STREAM, step]).random(batch_size) < rate


def refused_keeps(seed: int, step: int, refused: np.ndarray, rate: float) -> np.ndarray | None:
    """(batch,) bool: which of stage-2 ``step``'s batch positions, refused-wish samples (``refused``, per
    position), train under "keep" instead of their told side (``train.refused_keep`` = ``rate``): the same
    target is the answer to both, and without it the keep command loses exactly the states where the expert
    stayed behind a slow leader because the lane beside was blocked. A pure function of (seed, step); None when
    ``rate`` is 0 (nothing drawn)."""
    if rate <= 0.0:
        return None
    return refused & (np.random.default_rng([seed, REFUSED_STREAM, step]).random(len(refused)) < rate)
