"""Training: a kind's stage 1 where it has one (VQ-BeT's RVQ-VAE), then its policy (encoders + GPT + heads, or
the baseline's network); ``train`` (``run``) does one run, ``drivebet train`` (``cli``) is its command.

The run folder RUN gets

- ``config.json``, ``stats.json``, ``model.safetensors``: the best model so far by validation
  L2 (mean of L2 at 1..6 s of the greedy plan), what ``Planner.load(RUN)`` reads;
- ``checkpoint/``: the latest training state (the same three files + ``training_state.pt``),
  written atomically every ``train.checkpoint_every`` steps, what ``--resume`` continues from;
- ``log.jsonl``: one record per step (each loss term, lr, grad norm, codebook usage,
  perplexity and dead codes) and one per validation (``"split": "val"``);
- ``best.json``: the validation figures of the model in ``model.safetensors``, and ``wall_s``,
  the wall-clock seconds of training (one-shot fits included) when it was validated.
- ``files.json``: each file's size and sha256 (``drivebet.integrity``; ``log.jsonl`` from the end of
  training on, ``checkpoint/`` in its own list).

Batches are a pure function of (seed, stage, step), dropout and dead-code re-initialisation
draw from torch's global RNG, which every checkpoint saves: a resumed run reproduces an
uninterrupted one bit for bit.

``train.device`` picks the CPU or a GPU (``drivebet.device``); the splits are moved there once.
Data-parallel runs (``torchrun ... -m drivebet train`` or ``drivebet train --ddp N``) split each
global batch over the processes; see ``Trainer`` (``loop``) for what runs where. The parts: ``sampling``
(which samples each step draws), ``resume`` (``--resume`` and ``train.init``), ``loop`` (the steps).
"""

from drivebet.train.cli import threads_text, train_and_report
from drivebet.train.loop import policy_targets
from drivebet.train.run import train
from drivebet.train.sampling import batch_indices, closing_leader, closing_repeats, sample_pool

__all__ = ["batch_indices", "closing_leader", "closing_repeats", "policy_targets", "sample_pool", "threads_text",
           "train", "train_and_report"]
