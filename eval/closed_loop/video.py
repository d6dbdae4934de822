"""``--video``: a GIF of one episode with the plan being tracked drawn on every frame.

Frames come from highway-env's own renderer (``render_mode="rgb_array"``, off-screen);
the plan (red) and, under sample-and-select, the other proposals (light blue) are drawn
on the image with highway-env's world-to-pixel mapping of that frame. ``record_video`` also drives a
log replay with its own drawing recorder (``eval.replay.render``); ``write_gif`` writes every GIF.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from PIL import Image

from drivebet.io import atomic_path
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import Decision
from eval.closed_loop.frames import ego_to_world
from eval.closed_loop.harness import EpisodeLog, OnStep, run_episode, source_of
from eval.closed_loop.world import HighwaySource, WorldSource

PLAN_COLOUR = np.array([230, 30, 30], dtype=np.uint8)
PROPOSAL_COLOUR = np.array([90, 170, 255], dtype=np.uint8)


def world_to_pixels(xy_world: np.ndarray, origin: np.ndarray, scaling: float) -> np.ndarray:
    """(P, 2) world points -> (P, 2) float pixel (column, row) of a highway-env surface.

    highway-env's frame is the world's with y mirrored; a surface maps (x, y) to
    ((x - origin_x) * scaling, (y - origin_y) * scaling).
    """
    env_xy = np.column_stack([xy_world[:, 0], -xy_world[:, 1]])
    return (env_xy - origin[None]) * scaling


def draw_polyline(image: np.ndarray, pixels: np.ndarray, colour: np.ndarray, thickness: int = 2) -> None:
    """Draw the polyline through (P, 2) pixel points onto ``image`` (H, W, 3) in place, clipped to it."""
    if len(pixels) < 2:
        return
    seg = np.diff(pixels, axis=0)
    n = np.maximum(np.ceil(np.abs(seg).max(axis=1)).astype(int), 1)
    # one dot per pixel of length along every segment
    idx = np.repeat(np.arange(len(seg)), n)
    frac = np.concatenate([np.arange(k) / k for k in n])
    pts = pixels[idx] + seg[idx] * frac[:, None]
    offsets = np.arange(thickness) - thickness // 2
    cols = (np.round(pts[:, 0])[:, None, None] + offsets[None, :, None]).astype(int)
    rows = (np.round(pts[:, 1])[:, None, None] + offsets[None, None, :]).astype(int)
    cols, rows = np.broadcast_arrays(cols, rows)
    h, w = image.shape[:2]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    image[rows[inside], cols[inside]] = colour


class FrameRecorder:
    """``run_episode`` step callback: renders every ``every``-th step and draws the plans on it."""

    hold_s = 0.0        # the GIF as ``write_gif`` writes it: no hold, each frame's own palette
    palette = None

    def __init__(self, every: int) -> None:
        self.every = every
        self.count = 0
        self.frames: list[np.ndarray] = []

    def __call__(self, world, decision: Decision, anchor: np.ndarray | None, plan: np.ndarray | None) -> None:
        self.count += 1
        if (self.count - 1) % self.every:
            return
        image = np.array(world.env.render(), dtype=np.uint8)
        surface = world.env.viewer.sim_surface
        origin, scaling = np.asarray(surface.origin, dtype=np.float64), float(surface.scaling)
        if anchor is not None and decision.proposals is not None:
            for i, p in enumerate(decision.proposals):
                if i != decision.chosen and np.isfinite(p).all():
                    draw_polyline(image, world_to_pixels(ego_to_world(p, anchor)[:, :2], origin, scaling),
                                  PROPOSAL_COLOUR, 1)
        if anchor is not None and plan is not None:
            path = np.vstack([anchor[None], ego_to_world(plan, anchor)])
            draw_polyline(image, world_to_pixels(path[:, :2], origin, scaling), PLAN_COLOUR, 2)
        self.frames.append(image)


def write_gif(frames: list[np.ndarray], out: str | Path, fps: int, hold_s: float = 0.0,
              palette: list[tuple[int, int, int]] | None = None) -> None:
    """Write ``frames`` (each (H, W, 3) uint8) as a looping GIF at ``out`` (atomically), ``fps`` frames a
    second, the last one shown ``hold_s`` s longer (a crash stays on screen before the loop restarts).

    ``palette`` (at most 256 RGB colours): every pixel is mapped to its nearest colour, no dithering (fast,
    exact for frames drawn in those colours); None: each frame's own adaptive palette (rendered frames).
    """
    duration = [1000.0 / fps] * len(frames)
    duration[-1] += 1000.0 * hold_s
    with atomic_path(out) as tmp:
        if palette is None:
            iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=duration if hold_s else duration[0],
                        loop=0)
            return
        flat = [c for rgb in palette for c in rgb]
        table = Image.new("P", (1, 1))
        table.putpalette(flat + flat[:3] * (256 - len(palette)))
        images = [Image.fromarray(f).quantize(palette=table, dither=Image.Dither.NONE) for f in frames]
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)


def record_video(driver, source: str | WorldSource, run_seed: int, cfg: ClosedLoopConfig, out: str | Path,
                 episode: int | None = None, recorder: OnStep | None = None) -> EpisodeLog:
    """Drive episode ``episode`` (default ``cfg.video.episode``) of ``source`` (a highway-env id or a
    WorldSource, e.g. a scenario's) with rendering on and write it as a GIF at ``out``.

    ``recorder``: the step callback whose ``frames`` are written, with its ``hold_s`` and ``palette``
    (``write_gif``); default a ``FrameRecorder`` of highway-env's renderer at ``cfg.video``'s screen size
    (a log replay passes its own drawing one, ``eval.replay.render.ReplayRecorder``).
    """
    v = cfg.video
    source = source_of(source, cfg)
    if recorder is None:
        screen = {"screen_width": v.screen_width, "screen_height": v.screen_height}
        source = dataclasses.replace(source, env_config={**source.env_config, **screen})
        recorder = FrameRecorder(v.every)
    log = run_episode(driver, source, run_seed, v.episode if episode is None else episode, cfg, render=True,
                      on_step=recorder)
    write_gif(recorder.frames, out, v.fps, recorder.hold_s, recorder.palette)
    return log


def record_videos(specs: list, source: str | HighwaySource, run_seed: int, cfg: ClosedLoopConfig, folder: Path,
                  prefix: str = "video") -> list[str]:
    """``record_video`` of every driver spec (``eval.closed_loop.evaluate.DriverSpec``) into
    ``folder/{prefix}_{label}.gif``; the file names, in ``specs`` order."""
    from eval.closed_loop.evaluate import make_driver

    names = [f"{prefix}_{spec.label}.gif" for spec in specs]
    for spec, name in zip(specs, names, strict=True):
        record_video(make_driver(spec, cfg), source, run_seed, cfg, Path(folder) / name)
    return names
