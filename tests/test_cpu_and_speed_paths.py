"""Thread policy, precision choice and the speed paths of training (same maths, cheaper ops)."""

import os
import subprocess
import sys

import numpy as np
import torch

from drivebet.config import default_config_path, load_config
from drivebet.cpu import SlowdownWatch, ThreadGovernor, auto_threads, resolve_precision, resolve_threads
from drivebet.model.config import GPTConfig
from drivebet.model.dropout import dropout, keep_mask
from drivebet.model.gpt import MiniGPT
from drivebet.model.registry import build_model
from drivebet.train import policy_targets
from drivebet.train_config import RunConfig, TrainConfig

DIMS = {"history": 4, "history_features": 4, "ego_features": 10, "objects": 16, "object_features": 10, "horizon": 12}


def test_auto_threads_uses_the_cores_other_processes_leave_idle():
    assert auto_threads(busy_elsewhere=0.0, cores=2) == 2
    assert auto_threads(busy_elsewhere=0.4, cores=2) == 2           # under half a core: not a busy core
    assert auto_threads(busy_elsewhere=0.6, cores=2) == 1
    assert auto_threads(busy_elsewhere=2.0, cores=2) == 1           # never below one
    assert auto_threads(busy_elsewhere=0.0, cores=4) == 4
    assert auto_threads(busy_elsewhere=0.0, cores=16) == 8          # capped
    assert auto_threads(busy_elsewhere=5.6, cores=16) == 8          # 16 - 6 = 10 idle, capped at 8
    assert auto_threads(busy_elsewhere=12.2, cores=16) == 4
    assert resolve_threads(3) == 3


class _Readings:
    """Other processes' load, one value per reading the governor takes."""

    def __init__(self, *values: float):
        self.values, self.taken = list(values), 0

    def __call__(self) -> float:
        self.taken += 1
        return self.values.pop(0)


def _run(gov: ThreadGovernor, steps: int, seconds: float) -> list[tuple[int, int, str]]:
    """(step, new thread count, message) for every change in ``steps`` steps of ``seconds``."""
    changes = []
    for i in range(steps):
        text = gov.observe(seconds)
        if text is not None:
            changes.append((i, gov.threads, text))
    return changes


def test_thread_governor_follows_another_jobs_load_down_and_up():
    load = _Readings(0.0, 0.9, 1.0, 0.3, 0.0)
    gov = ThreadGovernor(2, cores=2, every=10, load=load, watch=SlowdownWatch(window=1000))
    changes = _run(gov, 50, 0.05)
    assert load.taken == 5                                          # one reading per 10 steps
    assert [(i, t) for i, t, _ in changes] == [(19, 1), (39, 2)]    # busy at reading 2, a light load at 4
    assert "keep 0.9 cores busy: continuing with 1 thread" in changes[0][2]
    assert "fell to 0.3 cores: continuing with 2 threads" in changes[1][2]


def test_thread_governor_tries_one_thread_on_a_slowdown_and_keeps_the_faster():
    load = _Readings(*[0.0] * 20)                                    # /proc/stat sees nothing
    gov = ThreadGovernor(2, cores=2, every=10, load=load, watch=SlowdownWatch(window=5, factor=1.6))
    assert _run(gov, 10, 0.05) == []                                 # the 2-thread step time is learnt
    changes = _run(gov, 5, 0.2)                                      # 4x slower: a neighbour load can't show
    assert [(i, t) for i, t, _ in changes] == [(4, 1)]
    assert "slowed from 50 to 200 ms with 2 threads: trying 1" in changes[0][2]
    changes = _run(gov, 5, 0.1)                                      # 1 thread beats the slowed 2: contention
    assert [(i, t) for i, t, _ in changes] == [(4, 1)] and "continuing with 1 thread" in changes[0][2]
    assert gov.hold == 2
    changes = _run(gov, 30, 0.05)                                    # back after 2 idle readings, not 1
    assert [(i, t) for i, t, _ in changes] == [(19, 2)]
    changes = _run(gov, 10, 0.05) + _run(gov, 5, 0.2) + _run(gov, 5, 0.1)   # again: now 4 readings
    assert [t for _, t, _ in changes] == [1, 1] and gov.hold == 4
    changes = _run(gov, 50, 0.05)
    assert [(i, t) for i, t, _ in changes] == [(39, 2)]


def test_thread_governor_goes_back_at_once_when_one_thread_is_no_faster():
    gov = ThreadGovernor(2, cores=2, every=1000, load=_Readings(), watch=SlowdownWatch(window=5, factor=1.6))
    _run(gov, 10, 0.05)
    assert [t for _, t, _ in _run(gov, 5, 0.12)] == [1]              # the whole machine got slower ...
    changes = _run(gov, 5, 0.2)                                      # ... and 1 thread is slower still
    assert [(i, t) for i, t, _ in changes] == [(4, 2)] and "1 thread: 200 ms per step, 2 threads: 120: back to 2 threads" in changes[0][2]
    assert gov.hold == 1
    assert _run(gov, 20, 0.12) == []                                 # the slower level is the new baseline


def test_thread_governor_tries_one_thread_next_to_a_light_load_and_waits_longer_after_each_verdict():
    load = _Readings(*[0.3] * 40)                                    # a process busy 30 % of the time
    gov = ThreadGovernor(2, cores=2, every=10, load=load, watch=SlowdownWatch(window=5, factor=10))
    changes = _run(gov, 10, 0.05)                                    # reading 1: a light load, 2 threads kept
    assert [(i, t) for i, t, _ in changes] == [(9, 1)]               # ... but tested against 1 thread
    assert "0.3 cores busy now and then, 50 ms per step with 2 threads: trying 1 thread" in changes[0][2]
    changes = _run(gov, 5, 0.08)                                     # 1 thread is slower: back to 2
    assert [(i, t) for i, t, _ in changes] == [(4, 2)] and gov.explore_wait == 2
    changes = _run(gov, 20, 0.05)                                    # the next trial after 2 light readings
    assert [(i, t) for i, t, _ in changes] == [(19, 1)]
    changes = _run(gov, 5, 0.04)                                     # now 1 thread wins: it stays ...
    assert [(i, t) for i, t, _ in changes] == [(4, 1)] and "continuing with 1 thread" in changes[0][2]
    assert gov.hold == 2 and gov.explore_wait == 2
    changes = _run(gov, 20, 0.04)                                    # ... until 2 readings allow 2 again
    assert [(i, t) for i, t, _ in changes] == [(19, 2)]


def test_precision_setting_is_passed_through_and_auto_is_a_real_choice():
    assert resolve_precision("fp32") == "fp32"
    assert resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto") in ("fp32", "bf16")


def test_slowdown_watch_fires_on_a_sustained_slowdown_only():
    watch = SlowdownWatch(window=5, factor=1.6)
    fired = [watch.observe(0.08) for _ in range(10)]                 # steady: never
    fired += [watch.observe(0.30) if i != 2 else watch.observe(0.08) for i in range(4)]
    assert not any(fired)
    assert watch.observe(0.30)                                       # median of the window 0.30 > 1.6 * 0.08
    watch.reset()
    assert not any(watch.observe(0.30) for _ in range(5))            # a new baseline after a reset


def test_keep_mask_keeps_one_minus_p_of_entries_independently():
    torch.manual_seed(0)
    m = keep_mask((1000, 1000), 0.1)
    assert m.shape == (1000, 1000) and m.dtype == torch.bool
    rate = m.float().mean().item()
    assert abs(rate - 0.9) < 0.002                                   # 1e6 draws: sd of the rate 0.0003
    # the two 15-bit halves of each int32 must not be correlated: neighbours are independent
    a, b = m.flatten()[0::2].float(), m.flatten()[1::2].float()
    assert abs((a * b).mean().item() - 0.81) < 0.003
    torch.manual_seed(0)
    assert torch.equal(keep_mask((1000, 1000), 0.1), m)              # seeded by torch's global generator


def test_dropout_is_inverted_and_off_in_eval():
    x = torch.ones(200, 500)
    torch.manual_seed(1)
    y = dropout(x, 0.25, True)
    kept = y != 0
    assert torch.allclose(y[kept], torch.full_like(y[kept], 1 / 0.75))
    assert abs(y.mean().item() - 1.0) < 0.01
    assert dropout(x, 0.25, False) is x


def test_last_only_gives_the_last_token_of_the_full_pass():
    torch.manual_seed(0)
    gpt = MiniGPT(GPTConfig(n_layer=3, n_head=2, n_embd=16, dropout=0.1)).eval()
    x = torch.randn(5, 4, 16)
    present = torch.tensor([[True, True, False, True]] * 5)
    full = gpt(x, present)
    last = gpt(x, present, last_only=True)
    assert last.shape == (5, 1, 16)
    torch.testing.assert_close(last[:, 0], full[:, -1], rtol=1e-5, atol=1e-6)


def _tiny(kind: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig), DIMS)


def test_policy_targets_once_per_sample_equal_the_per_step_ones_bit_for_bit():
    # bit for bit at one thread; with more, a matrix product's split over threads depends on its
    # row count (7-row blocks here vs a 16-row batch), so the decoded targets agree to rounding only
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _check_policy_targets()
    finally:
        torch.set_num_threads(before)


def _check_policy_targets():
    model = _tiny("vqbet")
    model.train()
    model.rvq.eval()                                                  # as the trainer's stage 2
    g = torch.Generator().manual_seed(1)
    n = 50
    target = torch.randn(n, 12, 3, generator=g)
    mask = torch.arange(12)[None] < torch.randint(4, 13, (n, 1), generator=g)
    whole = policy_targets(model, target, mask, rows=7)               # 8 blocks, the last of 1
    assert whole["codes"].shape == (n, 2) and whole["codes"].dtype == torch.long
    assert whole["decoded"].shape == (n, 12, 3)
    assert len(whole["codes"].unique()) > 3                           # real assignments, not one code
    obs = {"ego_state": torch.randn(n, 10, generator=g), "ego_history": torch.randn(n, 4, 4, generator=g),
           "ego_history_mask": torch.ones(n, 4, dtype=torch.bool), "objects": torch.randn(n, 16, 10, generator=g),
           "objects_mask": torch.rand(n, 16, generator=g) < 0.5, "command": torch.zeros(n, dtype=torch.long)}
    idx = torch.randperm(n, generator=g)[:16]
    batch = ({k: v[idx] for k, v in obs.items()}, target[idx], mask[idx])
    per_step = model.policy_targets(target[idx], mask[idx])
    for k in whole:
        assert torch.equal(whole[k][idx], per_step[k]), k
    losses = []
    for extra in ((), ({k: v[idx] for k, v in whole.items()},)):
        torch.manual_seed(3)                                          # the same dropout masks
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss, logs = model.policy_loss(*batch, *extra)
        losses.append(torch.stack([loss, *logs.values()]))
    assert torch.equal(losses[0], losses[1])


def test_batch_indices_partition_each_epoch_in_a_seeded_order_and_are_the_callers_to_keep():
    from drivebet.train import batch_indices
    n, bs = 1003, 100                                                # 10 full batches per epoch, 3 left out
    epoch0 = [batch_indices(5, 2, s, n, bs) for s in range(10)]
    drawn = np.concatenate(epoch0)
    assert len(np.unique(drawn)) == 1000                             # no sample twice within an epoch
    assert drawn.tolist() == np.random.default_rng([5, 2, 0]).permutation(n)[:1000].tolist()
    again = batch_indices(5, 2, 13, n, bs)                           # epoch 1, its 4th batch
    assert again.tolist() == np.random.default_rng([5, 2, 1]).permutation(n)[300:400].tolist()
    assert not np.array_equal(batch_indices(5, 1, 0, n, bs), epoch0[0])   # each stage its own order
    epoch0[1][:] = -1                                                # a caller may change its copy ...
    assert batch_indices(5, 2, 1, n, bs).min() >= 0                  # ... without changing later draws


def test_bench_contention_runs_each_case_and_auto_gives_a_core_to_a_busy_neighbour(tmp_path):
    from drivebet.cpu import usable_cores
    from eval.bench.model import contention_benchmark, synthetic_samples

    data = synthetic_samples(tmp_path / "samples", 600, 64)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["train.threads=auto"])
    before = torch.get_num_threads()
    try:
        lines = contention_benchmark(cfg, str(data), 3)
    finally:
        torch.set_num_threads(before)
    assert lines[0].startswith(f"model vqbet, batch {cfg.train.batch_size}, {usable_cores()} cores, train.threads: auto, "
                               "3 stage-2 steps")
    busy = next(line for line in lines if line.startswith("one busy process, train.threads=auto"))
    used = int(busy.split("(")[1].split(" threads")[0].split("-")[0])
    assert used <= max(1, usable_cores() - 1)                        # the busy core was left to its process
    assert "target <= 1.5x" in busy
    assert any(line.startswith("one busy process, 2 threads pinned: ") for line in lines)
    light = next(line for line in lines if line.startswith("one process busy 30 % of each 100 ms (250 steps)"))
    assert "1 thread pinned: " in light
    assert all(float(line.split(" ms/step")[0].split()[-1]) > 0 for line in lines[1:])


def _fresh_process(code: str, drop: tuple[str, ...]) -> subprocess.CompletedProcess:
    """``code`` run by a new interpreter whose environment lacks the variables ``drop``."""
    env = {k: v for k, v in os.environ.items() if k not in drop}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_the_defaults_are_a_fixed_thread_count_and_torch_ops_so_bits_follow_seed_and_config():
    # the load-following governor and the C kernels change a run's last bits: both are opt-in
    assert TrainConfig().threads == 1
    for name in ("vqbet.yaml", "mlp.yaml", "ditflow.yaml", "bet.yaml", "arbet.yaml"):
        assert load_config(default_config_path(name), RunConfig).train.threads == 1, name
    done = _fresh_process("from drivebet.model import kernels, attention, dropout; "
                          "print(kernels.enabled(), attention.fused_available(), dropout._kernel() is None); "
                          "print(kernels.describe())", drop=("DRIVEBET_KERNELS",))
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["False False True", "C kernels off (opt-in: DRIVEBET_KERNELS=1): torch ops"]


def test_a_rendered_frame_is_drawn_and_sdl_prints_no_error_without_a_runtime_folder():
    code = ("import numpy as np; from data_tools.highway.env import make_env; "
            "env = make_env('highway-fast-v0', {}, 0, render=True); f = env.render(); env.close(); "
            "print(f.shape, len(np.unique(f.reshape(-1, 3), axis=0)), int(f.min()), int(f.max()))")
    done = _fresh_process(code, drop=("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER", "SDL_AUDIODRIVER"))
    assert done.returncode == 0, done.stderr
    assert "error" not in done.stderr.lower(), done.stderr
    shape, colours, low, high = done.stdout.strip().rsplit(" ", 3)
    assert shape == "(150, 600, 3)" and int(colours) >= 4 and (int(low), int(high)) != (0, 0)   # road, lanes, cars
