"""The C kernels (drivebet/model/kernels): attention against the torch attention; how kernels are built,
cached, turned off and timed."""

import os
import subprocess
import sys

import pytest
import torch

from drivebet.model import attention as A
from drivebet.model import kernels
from drivebet.model.config import GPTConfig
from drivebet.model.dropout import fast_keep_mask
from drivebet.model.gpt import MiniGPT

with kernels.only(kernels.names()):     # opt-in: built here whatever the environment says
    HAVE_KERNEL = A.fused_available()
needs_kernel = pytest.mark.skipif(not HAVE_KERNEL, reason=f"no attention kernel here: "
                                  f"{kernels.unavailable_reason.get('attention', 'kernels off')}")
pytestmark = pytest.mark.usefixtures("kernels_on")


def _case(b: int, n: int, h: int, e: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """qkv (B, L, 3D) float64 and a causal mask with some absent keys (key 0 always present)."""
    g = torch.Generator().manual_seed(seed)
    qkv = torch.randn(b, n, 3 * h * e, generator=g, dtype=torch.float64)
    present = torch.rand(b, 1, 1, n, generator=g) > 0.3
    present[..., 0] = True
    return qkv, torch.ones(n, n, dtype=torch.bool).tril()[None, None] & present


@needs_kernel
@pytest.mark.parametrize("b,n,q,h,e,p,training", [
    (7, 4, 4, 6, 20, 0.0, True),     # VQ-BeT's shape: 4 tokens, 6 heads of 20
    (7, 4, 1, 6, 20, 0.1, True),     # its last block: the action query only, with dropout
    (5, 9, 3, 3, 8, 0.3, True),
    (5, 9, 9, 2, 5, 0.3, False),     # eval: no dropout although p > 0
])
def test_fused_attention_equals_torch_in_value_gradient_and_random_stream(b, n, q, h, e, p, training):
    """Same output and qkv gradient as the textbook attention (computed in float64) to fp32
    rounding, given the mask the fused one draws (``fast_keep_mask``, one seed from torch's
    generator: the random stream moves on as far)."""
    qkv, attend = _case(b, n, h, e)
    grad = torch.randn(b, q, h * e, dtype=torch.float64)
    torch.manual_seed(3)
    keep = fast_keep_mask((b, h, q, n), p) if training and p > 0 else None
    after_mask = torch.randint(0, 2 ** 30, (4,))
    ref = qkv.clone().requires_grad_()
    want = A.attention_torch(ref, attend, q, h, p, training, keep=keep)
    want.backward(grad)
    x = qkv.float().requires_grad_()
    torch.manual_seed(3)
    got = A.attention_fused(x, attend, q, h, p, training)
    got.backward(grad.float())
    after_fused = torch.randint(0, 2 ** 30, (4,))
    assert got.shape == (b, q, h * e) and got.dtype == torch.float32
    assert torch.allclose(got.double(), want, atol=2e-6, rtol=1e-5)
    assert torch.allclose(x.grad.double(), ref.grad, atol=2e-6, rtol=1e-5)
    assert torch.equal(after_mask, after_fused)
    if keep is not None:
        assert 0 < keep.float().mean() < 1
    # only the last q positions get a query gradient
    d = h * e
    assert torch.all(x.grad[:, : n - q, :d] == 0)


@needs_kernel
def test_fused_attention_never_reads_a_masked_key_and_gives_zeros_to_a_query_that_reads_none():
    qkv, _ = _case(2, 4, 2, 3)
    x = qkv.float()
    attend = torch.ones(4, 4, dtype=torch.bool).tril()[None, None].repeat(2, 1, 1, 1)
    attend[0, 0, :, 2] = False           # key 2 of sample 0 absent for every query
    attend[1, 0, 3] = False              # query 3 of sample 1 may read nothing
    changed = x.clone()
    changed[0, 2, 6:] = 1e3              # key and value of the absent token
    a = A.attention_fused(x, attend, 4, 2, 0.0, False)
    b = A.attention_fused(changed, attend, 4, 2, 0.0, False)
    assert torch.equal(a[0, [0, 1, 3]], b[0, [0, 1, 3]])
    assert torch.equal(a[1, 3], torch.zeros(6))


@needs_kernel
def test_attention_picks_the_kernel_on_the_cpu_and_gpt_outputs_agree_under_bf16_autocast():
    torch.manual_seed(0)
    gpt = MiniGPT(GPTConfig(n_layer=3, n_head=6, n_embd=120, dropout=0.1)).eval()
    x = torch.randn(16, 4, 120)
    calls = []
    fused = A._FusedAttention.apply

    def counting(*args):
        calls.append(1)
        return fused(*args)

    A._FusedAttention.apply = counting
    try:
        outs = []
        for on in (["attention"], []):
            with kernels.only(on), torch.autocast("cpu", dtype=torch.bfloat16):
                outs.append(gpt(x, last_only=True).float())
    finally:
        A._FusedAttention.apply = fused
    assert len(calls) == 3               # one per layer on the kernel pass, none on the torch pass
    # bf16 rounding of the torch pass's attention products is the difference
    assert (outs[0] - outs[1]).abs().max() < 0.05
    assert (outs[0] - outs[1]).abs().mean() < 0.01


def _fresh(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=120)


def test_kernels_off_and_without_a_compiler_the_torch_attention_is_used(tmp_path):
    code = ("from drivebet.model import attention as A, dropout as D, kernels; "
            "print(A.fused_available(), D._kernel() is None, kernels.unavailable_reason.get('attention', ''))")
    off = _fresh(code, DRIVEBET_KERNELS="0", DRIVEBET_KERNEL_CACHE=str(tmp_path / "a"))
    assert off.returncode == 0, off.stderr
    assert off.stdout.split()[:2] == ["False", "True"]
    assert not (tmp_path / "a").exists()
    nocc = _fresh(code, PATH=str(tmp_path / "empty"), CC="", DRIVEBET_KERNEL_CACHE=str(tmp_path / "b"))
    assert nocc.returncode == 0, nocc.stderr
    assert nocc.stdout.startswith("False True no C compiler")


def _with_compiler(tmp_path, script: str, code: str) -> list[str]:
    """The first two lines ``code`` prints in a fresh process whose C compiler is the shell ``script``."""
    cc = tmp_path / "bin" / "cc"
    cc.parent.mkdir()
    cc.write_text("#!/bin/sh\n" + script)
    cc.chmod(0o755)
    done = _fresh(code, CC=str(cc), DRIVEBET_KERNEL_CACHE=str(tmp_path / "cache"))
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()[:2]


def test_a_failing_compiler_is_reported_and_leaves_no_partial_library(tmp_path):
    code = ("from drivebet.model import attention as A, kernels; "
            "print(A.fused_available()); print(kernels.unavailable_reason['attention'])")
    first, reason = _with_compiler(tmp_path, "echo 'badcc: broken' >&2\nexit 1\n", code)
    assert first == "False"
    assert "attention.c" in reason and "badcc: broken" in reason
    assert list((tmp_path / "cache").iterdir()) == []


@needs_kernel
def test_the_library_is_built_once_per_cache_and_reused(tmp_path):
    code = "from drivebet.model import attention as A; print(A.fused_available())"
    env = {"DRIVEBET_KERNEL_CACHE": str(tmp_path)}
    assert _fresh(code, **env).stdout.strip() == "True"
    built = sorted(tmp_path.iterdir())
    assert [f.name.split("-")[0] for f in built] == ["attention"] and built[0].suffix == ".so"
    stamp = built[0].stat().st_mtime_ns
    assert _fresh(code, **env).stdout.strip() == "True"
    assert sorted(tmp_path.iterdir()) == built and built[0].stat().st_mtime_ns == stamp


@needs_kernel
def test_fused_attention_reads_and_writes_bf16_rounded_as_torch_rounds():
    """bf16 qkv (what the qkv linear gives under autocast): the output is the fp32 result rounded to
    bf16 exactly as torch rounds, and the gradient comes back in bf16 within its rounding."""
    qkv, attend = _case(32, 4, 6, 20, seed=1)
    qkv = qkv.bfloat16()
    grad = torch.randn(32, 4, 120).bfloat16()
    x = qkv.clone().requires_grad_()
    y = A.attention_fused(x, attend, 4, 6, 0.0, True)
    y.backward(grad)
    assert y.dtype == torch.bfloat16 and x.grad.dtype == torch.bfloat16
    as_fp32 = A.attention_fused(qkv.float(), attend, 4, 6, 0.0, True)
    assert torch.equal(y.detach(), as_fp32.bfloat16())
    ref = qkv.double().requires_grad_()
    A.attention_torch(ref, attend, 4, 6, 0.0, True).backward(grad.double())
    assert torch.allclose(x.grad.double(), ref.grad, rtol=2 ** -7, atol=1e-3)


@needs_kernel
def test_bench_kernels_times_each_set_of_kernels_in_one_process(tmp_path):
    from drivebet.config import default_config_path, load_config
    from drivebet.train_config import RunConfig
    from eval.bench.model import kernels_benchmark, synthetic_samples

    data = synthetic_samples(tmp_path / "samples", 600, 64)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["gpt.dropout=0.1", "train.threads=1"])
    used = []
    fused = A._FusedAttention.apply

    def counting(*args):
        used.append(sorted(kernels._only))
        return fused(*args)

    A._FusedAttention.apply = counting
    try:
        lines = kernels_benchmark(cfg, str(data), 3, 1)
    finally:
        A._FusedAttention.apply = fused
    assert kernels._only is None                              # the environment's choice again afterwards
    built = [n for n in kernels.names() if kernels.library(n) is not None]
    assert [line.split()[0] for line in lines[1:]] == ["torch"] + ["+"] * len(built)
    assert lines[1].endswith("= 1.00x the torch ops' speed")
    assert all(float(line.split("ms/step")[0].split()[-1]) > 0 for line in lines[1:])
    # the attention kernel ran in every variant that includes it, as often in each, and in no other
    runs = {tuple(names): used.count(names) for names in used}
    assert set(runs) == {tuple(built[:i]) for i in range(built.index("attention") + 1, len(built) + 1)}
    assert len(set(runs.values())) == 1 and min(runs.values()) >= 3 * cfg.gpt.n_layer


@needs_kernel
def test_threaded_kernels_share_torchs_openmp_and_give_the_same_bits_at_any_thread_count():
    from drivebet.model.dropout import dropout
    if not kernels.torch_uses_libgomp():
        pytest.skip("torch does not run on GNU OpenMP here: the kernels are built single-threaded")
    assert kernels.threads("attention") == torch.get_num_threads()
    gomp = {line.split()[-1] for line in open("/proc/self/maps") if "libgomp" in line}
    assert len(gomp) == 1, gomp                     # torch's runtime, not a second pool of workers
    qkv, attend = _case(64, 5, 4, 16, seed=3)
    qkv = qkv.bfloat16().requires_grad_()
    x = torch.randn(40_000, dtype=torch.bfloat16, requires_grad=True)   # above the dropout's split size
    before, results = torch.get_num_threads(), []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            torch.manual_seed(7)
            y = A.attention_fused(qkv, attend, 3, 4, 0.2, True)
            (dq,) = torch.autograd.grad(y, qkv, torch.linspace(-1, 1, y.numel()).view_as(y))
            z = dropout(x, 0.3, True)
            (dx,) = torch.autograd.grad(z, x, torch.ones_like(z))
            results.append([t.detach().float() for t in (y, dq, z, dx, fast_keep_mask((50_000,), 0.3).float())])
    finally:
        torch.set_num_threads(before)
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(results[0], other, strict=True))


@needs_kernel
def test_where_openmp_does_not_build_the_kernels_are_built_single_threaded(tmp_path):
    refuses_openmp = 'for a in "$@"; do [ "$a" = -fopenmp ] && { echo "no libgomp" >&2; exit 1; }; done\nexec gcc "$@"\n'
    code = ("import torch; from drivebet.model import attention as A, kernels; torch.set_num_threads(2); "
            "print(A.fused_available(), kernels.threads('attention')); print(kernels.describe())")
    first, line = _with_compiler(tmp_path, refuses_openmp, code)
    assert first == "True 1"
    assert "attention (1 thread)" in line
