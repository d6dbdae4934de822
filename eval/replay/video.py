"""``drivebet eval replay --video``: GIFs of chosen replay episodes per driver, drawn top-down (``eval.replay.render``).

Which episodes, for every row (the planners and both references): ``--video-episodes I ...``
(indices into the replayed selection; default 0) and the row's first ``--video-crashes N`` (default
5) episodes with a collision. Each is driven again after the evaluation with the recorder reading the
world (a replay episode is a deterministic function of its key, the run seed and the driver), so the
evaluation's figures are those of a run without ``--video``; a re-driven episode whose figures differ
from the evaluated one is reported on stderr. File names: ``video_{driver}_ep{episode:03d}_{scene}.gif``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from drivebet.errors import ConfigError
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import TIMING_KEYS, DriverSpec
from eval.closed_loop.metrics import episode_metrics
from eval.closed_loop.video import record_video
from eval.replay.evaluate import REFERENCES, replay_closed_loop_config, replay_driver
from eval.replay.render import ReplayRecorder
from eval.replay.world import ReplaySource

DEFAULT_EPISODES = (0,)
DEFAULT_CRASHES = 5


def video_request(video: bool, episodes: list[int] | None, crashes: int | None, n: int) -> tuple[list[int], int]:
    """(episodes drawn for every driver, collision episodes per driver) of the ``--video`` options, checked
    against the ``n`` replayed episodes; ConfigError for an option without ``--video``, an index out of
    range, a negative count, or a request that draws nothing."""
    if not video:
        given = [name for name, v in (("--video-episodes", episodes), ("--video-crashes", crashes)) if v is not None]
        if given:
            raise ConfigError(f"{given[0]}: needs --video")
        return [], 0
    episodes = list(DEFAULT_EPISODES) if episodes is None else list(dict.fromkeys(episodes))
    crashes = DEFAULT_CRASHES if crashes is None else crashes
    bad = [i for i in episodes if not 0 <= i < n]
    if bad:
        raise ConfigError(f"--video-episodes: {', '.join(map(str, bad))} not among the {n} replayed episode(s) "
                          f"(0 to {n - 1})")
    if crashes < 0:
        raise ConfigError(f"--video-crashes: must be >= 0, got {crashes}")
    if not episodes and not crashes:
        raise ConfigError("--video: no episode to draw (--video-episodes names none and --video-crashes is 0)")
    return episodes, crashes


def video_episodes(evaluated: list[dict[str, Any]], episodes: list[int], crashes: int) -> list[int]:
    """One driver's episodes to draw, ascending: ``episodes`` and its first ``crashes`` with a collision."""
    hit = [i for i, m in enumerate(evaluated) if m["collided"]][:crashes]
    return sorted(set(episodes) | set(hit))


def write_replay_videos(specs: list[DriverSpec], source: ReplaySource, seed: int, cfg: ClosedLoopConfig,
                        result: dict[str, Any], folder: Path, episodes: list[int], crashes: int) -> list[str]:
    """Draw every row's chosen episodes (``video_episodes`` of its evaluated ones in ``result``) into
    ``folder``; the file names, row by row."""
    cfg = replay_closed_loop_config(cfg)
    names = []
    for row in [*specs, *REFERENCES]:
        label = row if isinstance(row, str) else row.label
        evaluated = result["drivers"][label]["episodes"]
        for ep in video_episodes(evaluated, episodes, crashes):
            name = f"video_{label}_ep{ep:03d}_{source.episodes[ep].scene_id}.gif"
            recorder = ReplayRecorder(label, cfg.video.every, source.cfg.video)
            log = record_video(replay_driver(row, cfg), source, seed, cfg, Path(folder) / name, ep, recorder)
            again = {k: v for k, v in episode_metrics(log, cfg.metrics).items() if k not in TIMING_KEYS}
            if again != {k: evaluated[ep].get(k) for k in again}:       # the evaluation added its score
                print(f"drivebet: warning: {name}: the re-driven episode's figures differ from the evaluated "
                      f"episode {ep} of {label}", file=sys.stderr)
            names.append(name)
    return names
