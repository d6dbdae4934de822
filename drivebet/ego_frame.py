"""World frame <-> ego frame: the ego frame of a pose (x, y, yaw) has x forward, y left and its origin at the
pose. ``EgoFrame`` holds B poses with the cosine and sine of their yaw, computed once for every array an
observation moves into the frame."""

from __future__ import annotations

import functools

import numpy as np


def per_sample(a: np.ndarray) -> np.ndarray | np.floating:
    """A per-sample array (B,) shaped to broadcast along each sample's row: (B, 1), or its one value as a scalar
    when B = 1 (the closed loop's case: the same products, fewer numpy calls)."""
    return a[0] if len(a) == 1 else a[:, None]


def wrap_one(a: float) -> float:
    """``road.wrap_angle`` of one angle on a Python float: the same bits (Python's float % is numpy's remainder: fmod,
    then the divisor's sign), without a numpy call."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@functools.lru_cache(maxsize=64, typed=True)
def scaled_range(scale: float, start: int, stop: int) -> np.ndarray:
    """``scale * np.arange(start, stop)``, computed once per arguments (read-only: shared between calls)."""
    out = scale * np.arange(start, stop)
    out.flags.writeable = False
    return out


class EgoFrame:
    """The ego frames of B poses (B, 3) world x, y, yaw: ``xy`` moves world points into them."""

    def __init__(self, pose: np.ndarray):
        self.x, self.y, self.yaw = pose[:, 0], pose[:, 1], pose[:, 2]
        self.cos, self.sin = np.cos(self.yaw), np.sin(self.yaw)
        if len(self.x) == 1:    # one pose: the terms of ``xy`` as 0-d arrays, broadcast anywhere (cheaper than scalars)
            self._one = (self.x[0, ...], self.y[0, ...], self.cos[0, ...], self.sin[0, ...], (-self.sin)[0, ...])
            self._terms = None
        else:                   # (5, B)
            self._one, self._terms = None, np.array([self.x, self.y, self.cos, self.sin, -self.sin])

    def xy(self, x: np.ndarray, y: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame x, y of world points given as components x, y (..., B, ...) with the sample axis at
        ``axis`` (0: (B, ...))."""
        if self._one is not None:
            px, py, c, s, neg_s = self._one
        else:
            shape = [1] * x.ndim
            shape[axis] = len(self.x)
            px, py, c, s, neg_s = self._terms.reshape(5, *shape)     # shaped to broadcast against x
        dx, dy = x - px, y - py
        return c * dx + s * dy, neg_s * dx + c * dy


def to_ego_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (B, ..., 2) -> the ego frame of ``pose`` (B, 3) world x, y, yaw."""
    return np.stack(EgoFrame(pose).xy(xy[..., 0], xy[..., 1]), axis=-1)


def to_world_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Ego-frame points (B, ..., 2) of ``pose`` (B, 3) -> world points; inverse of ``to_ego_frame``."""
    p = pose.reshape(pose.shape[0], *([1] * (xy.ndim - 2)), 3)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([p[..., 0] + c * xy[..., 0] - s * xy[..., 1], p[..., 1] + s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def rotate_to_ego(vxy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World vectors (B, ..., 2) expressed in the ego frame of heading ``yaw`` (B,)."""
    y = yaw.reshape(yaw.shape[0], *([1] * (vxy.ndim - 2)))
    c, s = np.cos(y), np.sin(y)
    return np.stack([c * vxy[..., 0] + s * vxy[..., 1], -s * vxy[..., 0] + c * vxy[..., 1]], axis=-1)
