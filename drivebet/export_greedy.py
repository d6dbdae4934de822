"""The batch-1 greedy VQ-BeT plan as its own lean ONNX graph (``greedy.onnx`` of an export folder).

The closed loop's call - one observation, the argmax codes - costs in the general graph
(``drivebet.export``) more in onnxruntime's per-node overhead than in arithmetic: ~400 nodes after
onnxruntime's folding for ~5 MFLOP. This graph computes the same plan with the batch and sample axes
fixed to 1, in ~200 nodes, standard ONNX operators only:

- standardisation: ``x - mean`` stays in the graph (a feature's mean can be hundreds of its std: folded
  into a bias it would cancel digits), the division by the std is folded into each encoder's first
  Linear; an object slot is not masked before the object MLP (absent slots are masked after it); each
  mask is cast to float once, for its product and as features;
- the tokens and the action query are the rows of one (L, D) matrix, so each Linear is one Gemm with no
  Reshape around it; the position embeddings are in the encoders' last biases (the command's in its
  embedding table, an absent object's row is its embedding alone), the action query's row is a constant;
  the queries' 1/sqrt(E) is folded into the qkv weights and the causal mask is a constant (the objects'
  presence joins it when they are tokens);
- the codes are argmaxes, their probability one softmax over the Nq layers' logits gathered at the codes
  (the primary code's pick may be moved by ``primary_bias``); the RVQ decoder, a pure function of the
  codes, is a (K, ..., K, T*3) table of its K^Nq decoded chunks read by one GatherND (``MAX_TABLE``; the
  decoder MLP beyond); the target's std and mean and the offset head's last bias go into that table, the
  std into that Linear's weights, the constant-velocity residual and the lane frame's shift into one
  product with the raw ego state, and the lane frame's rotation is one (T*3, T*3) product built from
  (cos, sin) of the ego's lane yaw (one Sin of yaw + (pi/2, 0)).

Inputs: the observation arrays the general graph reads, at batch 1, and ``primary_bias`` (1, K);
outputs ``trajectories`` (1, 1, T, 3), ``codes`` (1, 1, Nq) int64 and ``probs`` (1, 1): ``Planner.plan``'s
greedy result, to float rounding.
"""

from __future__ import annotations

import io
import math
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from drivebet.model import kernels
from drivebet.normalize import LANE_LATERAL, LANE_YAW, SPEED, Normalizer

GREEDY_FILE = "greedy.onnx"
OPSET = 20              # as drivebet.export's general graph
OUTPUTS = ("trajectories", "codes", "probs")
MAX_TABLE = 4096        # decoded chunks K^Nq tabulated at most (4096 x 36 floats: 590 kB)


def supports_greedy(model: nn.Module) -> bool:
    """Whether ``model`` has the lean greedy graph: a VQ-BeT (code heads, RVQ, MiniGPT trunk)."""
    return all(hasattr(model, a) for a in ("heads", "rvq", "gpt", "encoder", "query"))


def _attention(x: torch.Tensor, qkv: tuple[torch.Tensor, torch.Tensor], heads: int, bias: torch.Tensor,
               queries: int) -> torch.Tensor:
    """``CausalSelfAttention`` before its projection, of the rows x (L, D) -> its output at the last
    ``queries`` rows (Q, D). ``qkv``: the projection's (weight, bias) with the queries' part already scaled
    by 1/sqrt(E); ``bias`` (Q, L): 0 where a query reads a key, -inf where not."""
    n, d = x.shape
    e = d // heads
    q, k, v = F.linear(x, *qkv).split(d, dim=1)                            # (L, D) each
    q = q[n - queries:].reshape(queries, heads, e).transpose(0, 1)         # (h, Q, E)
    k = k.reshape(n, heads, e).permute(1, 2, 0)                            # (h, E, L)
    v = v.reshape(n, heads, e).transpose(0, 1)                             # (h, L, E)
    return ((q @ k + bias).softmax(dim=-1) @ v).transpose(0, 1).reshape(queries, d)


def _first_scaled(seq: nn.Sequential, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The first Linear of ``seq`` with its input columns multiplied by ``scale``: (weight, bias)."""
    first = seq[0]
    return (first.weight * scale[None, :]).detach().contiguous(), first.bias.detach()


def _masked_flat(x: torch.Tensor, mean: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
    """(x - mean) zeroed where ``mask`` is False, flattened, then the mask as floats: (1, n), (1, m)."""
    m = mask.float()
    return [((x - mean) * m.unsqueeze(-1)).reshape(1, -1), m if m.dim() == 2 else m.reshape(1, -1)]


def _last_shifted(seq: nn.Sequential, shift: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The last Linear of ``seq`` with ``shift`` (D,) or (rows, D) added to its bias: (weight, bias)."""
    last = seq[-1]
    return last.weight.detach(), (last.bias + shift).detach()


class _GatherND(torch.autograd.Function):
    """``data[i_0, ..., i_n-1]`` for ``index`` (n,) int64: ONNX GatherND (a table read in one node)."""

    @staticmethod
    def forward(ctx, data: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return data[tuple(index.unbind(-1))]

    @staticmethod
    def symbolic(g, data, index):
        return g.op("GatherND", data, index)


def _apply_rest(seq: nn.Sequential, x: torch.Tensor, last: tuple[torch.Tensor, torch.Tensor] | None = None,
                first: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """``seq(x)`` with its first Linear replaced by ``first`` and its last by ``last`` (weight, bias; a (rows, D)
    bias is one Gemm's C) where given."""
    layers = list(seq)
    for i, layer in enumerate(layers):
        if i == 0 and first is not None:
            x = F.linear(x, *first)
        elif i == len(layers) - 1 and last is not None:
            x = torch.addmm(last[1], x, last[0].t())
        else:
            x = layer(x)
    return x


class GreedyPlan(nn.Module):
    """Raw batch-1 observation arrays and ``primary_bias`` -> (trajectories, codes, probs), greedy."""

    def __init__(self, model: nn.Module, normalizer: Normalizer, obs_keys: list[str], dims: dict[str, int]):
        super().__init__()
        self.model, self.obs_keys, self.mean = model, obs_keys, normalizer.mean
        self.k, self.nq = model.heads.k, model.heads.nq
        enc = model.encoder
        inv = {k: 1.0 / v.reshape(-1) for k, v in normalizer.std.items()}
        ego = [inv["ego_state"], inv["ego_history"].repeat(dims["history"]), torch.ones(dims["history"])]
        if enc.neighbours:
            ego += [inv["neighbours"], torch.ones(dims["neighbour_slots"])]
        self.ego_first = _first_scaled(enc.ego.net, torch.cat(ego))
        self.objects_first = _first_scaled(enc.objects.net, inv["objects"])
        self.lanes_first = None if enc.lanes is None else _first_scaled(
            enc.lanes.net, torch.cat([inv["lanes_ahead"], torch.ones(dims["lane_rows"] * dims["lane_points"])]))
        d, heads = model.gpt.ln_f.normalized_shape[0], model.gpt.blocks[0].attn.n_head
        scale = torch.cat([torch.full((d,), 1.0 / math.sqrt(d // heads)), torch.ones(2 * d)])   # q's, then k, v
        self.qkv = [((b.attn.qkv.weight * scale[:, None]).detach(), (b.attn.qkv.bias * scale).detach())
                    for b in model.gpt.blocks]
        pos = enc.pos.detach()                                               # (tokens, D)
        row = iter(range(len(pos)))
        self.ego_last = _last_shifted(enc.ego.net, pos[next(row)])
        self.command_table = None if enc.command is None else (enc.command.weight + pos[next(row)]).detach()
        self.lanes_last = None if enc.lanes is None else _last_shifted(enc.lanes.net, pos[next(row)])
        self.objects_pos = pos[next(row):]                                   # (1 | K, D): an absent object's row
        self.objects_last = _last_shifted(enc.objects.net, self.objects_pos)
        self.query_row = model.query[0].detach()                             # (1, D)
        n = len(pos) + 1
        self.causal = torch.zeros(n, n).masked_fill(~torch.ones(n, n, dtype=torch.bool).tril(), float("-inf"))
        self._decode_constants(normalizer, dims)

    @torch.no_grad()
    def _decode_constants(self, normalizer: Normalizer, dims: dict[str, int]) -> None:
        """The decoded-chunk table (target std and mean and the offset head's last bias folded in), that
        Linear's weight times the std, the raw ego state's map to the chunk's additive terms (constant
        velocity, lane frame's shift) and the lane frame's rotation basis."""
        heads, t = self.model.heads, dims["horizon"]
        self.std, self.target_mean = (v[normalizer.key].reshape(-1) for v in (normalizer.std, normalizer.mean))
        self.offset_last = None
        base = self.target_mean
        if heads.offset_head is not None:
            last = heads.offset_head[-1]
            self.offset_last = last.weight * self.std[:, None]
            base = base + last.bias * self.std
        self.base = base                                                     # (T*3,) added to every chunk
        self.table = None
        if self.k ** self.nq <= MAX_TABLE:
            grid = torch.cartesian_prod(*[torch.arange(self.k)] * self.nq).reshape(-1, self.nq)
            table = self.model.rvq.decode_codes(grid).reshape(len(grid), -1) * self.std + base
            self.table = table.reshape(*[self.k] * self.nq, -1)             # (K, ..., K, T*3)
        ego = torch.zeros(dims["ego_features"], t, 3)
        if normalizer.cv_times is not None:
            ego[SPEED, :, 0] = normalizer.cv_times
        self.rotate = None
        if normalizer.frame == "lane":
            ego[LANE_LATERAL, :, 1] = -1.0
            ego[LANE_YAW, :, 2] = -1.0
            basis = torch.zeros(3, 3, 3)
            basis[0, 0, 0] = basis[0, 1, 1] = 1.0                  # cos yaw
            basis[1, 1, 0], basis[1, 0, 1] = 1.0, -1.0              # sin yaw
            basis[2, 2, 2] = 1.0                                    # the heading passes
            r = torch.stack([torch.kron(torch.eye(t), m).reshape(-1) for m in basis])   # (3, (T*3)^2)
            self.rotate = (r[:2], r[2], torch.tensor([math.pi / 2, 0.0]))   # (cos, sin) -> the (T*3, T*3) product
        self.ego_to_chunk = ego.reshape(dims["ego_features"], -1) if ego.any() else None

    def tokens(self, raw: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Raw batch-1 observation -> the token rows with the action query last (L, D), position embeddings
        added, and each row's presence (L,) bool (None when every row is always present: pooled objects)."""
        enc, m = self.model.encoder, self.mean
        ego = [raw["ego_state"] - m["ego_state"], *_masked_flat(raw["ego_history"], m["ego_history"],
                                                                raw["ego_history_mask"])]
        if enc.neighbours:
            ego += _masked_flat(raw["neighbours"], m["neighbours"], raw["neighbours_mask"])
        rows = [_apply_rest(enc.ego.net, torch.cat(ego, dim=1), self.ego_last, self.ego_first)]    # (1, D)
        if self.command_table is not None:
            rows.append(F.embedding(raw["command"], self.command_table))
        if enc.lanes is not None:
            lanes = _masked_flat(raw["lanes_ahead"], m["lanes_ahead"], raw["lanes_ahead_mask"])
            rows.append(_apply_rest(enc.lanes.net, torch.cat(lanes, dim=1), self.lanes_last, self.lanes_first))
        objects = raw["objects"].reshape(-1, raw["objects"].shape[-1]) - m["objects"]                  # (K, Fo)
        mask = raw["objects_mask"].reshape(-1, 1)                                                       # (K, 1)
        tok = _apply_rest(enc.objects.net, objects, self.objects_last, self.objects_first)          # (K, D)
        present = None
        if enc.objects.pooled:
            # every token is finite, so the max is -inf exactly where no object is present
            pooled = torch.where(mask, tok, torch.tensor(float("-inf"))).amax(dim=0, keepdim=True)
            rows.append(torch.where(pooled == float("-inf"), self.objects_pos, pooled))
        else:
            rows.append(torch.where(mask, tok, self.objects_pos))
            ones = torch.ones(len(rows) - 1, dtype=torch.bool)
            present = torch.cat([ones, mask[:, 0], ones[:1]])
        rows.append(self.query_row)
        return torch.cat(rows, dim=0), present

    def trunk(self, x: torch.Tensor, present: torch.Tensor | None) -> torch.Tensor:
        """MiniGPT over the rows (L, D), ``present`` (L,) bool or None (all) -> its output at the action query
        (1, D)."""
        n = x.shape[0]
        bias = self.causal
        if present is not None:
            bias = bias.masked_fill(~present[None, :], float("-inf"))
        blocks = self.model.gpt.blocks
        for i, (block, qkv) in enumerate(zip(blocks, self.qkv, strict=True)):
            q = 1 if i == len(blocks) - 1 else n                   # the last block: the query's row only
            x = x[n - q:] + block.attn.proj(_attention(block.ln1(x), qkv, block.attn.n_head, bias[n - q:], q))
            x = x + block.mlp(block.ln2(x))
        return self.model.gpt.ln_f(x)

    def choose(self, h: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """h (1, D), primary_bias (1, K) -> the argmax codes layer by layer (Nq,), their probability (1, 1)
        and the sum of their embeddings (1, D)."""
        heads = self.model.heads
        picks, logits, embed = [], [], None
        for i in range(self.nq):
            logits.append(heads.logit_heads[i](h if i == 0 or not heads.cfg.sequential else torch.cat([h, embed], dim=1)))
            picks.append((logits[-1] + bias if i == 0 else logits[-1]).argmax(dim=-1))                 # (1,)
            e = heads.code_embed[i](picks[-1])
            embed = e if embed is None else embed + e
        codes = torch.cat(picks)                                                                       # (Nq,)
        p = torch.cat(logits).softmax(dim=-1).gather(1, codes[:, None])                                # (Nq, 1)
        return codes, p.prod(dim=0, keepdim=True), embed

    def decode(self, h: torch.Tensor, codes: torch.Tensor, embed: torch.Tensor,
               ego_state: torch.Tensor) -> torch.Tensor:
        """The chosen codes (Nq,) -> the ego-frame plan flattened (1, T*3)."""
        heads = self.model.heads
        if self.table is not None:
            chunk = _GatherND.apply(self.table, codes)                                  # (T*3,): broadcasts
        else:
            chunk = self.model.rvq.decode_codes(codes[None]).reshape(1, -1) * self.std + self.base
        if self.offset_last is not None:
            x = _apply_rest(heads.offset_head[:-1], torch.cat([h, embed], dim=1))
            chunk = torch.addmm(chunk, x, self.offset_last.t())
        if self.ego_to_chunk is not None:
            chunk = torch.addmm(chunk, ego_state, self.ego_to_chunk)
        if self.rotate is not None:
            basis, heading, shift = self.rotate
            cs = torch.sin(ego_state[:, LANE_YAW:LANE_YAW + 1] + shift)                            # (1, 2): cos, sin
            chunk = chunk @ torch.addmm(heading, cs, basis).reshape(chunk.shape[1], -1)
        return chunk

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        raw = dict(zip(self.obs_keys, inputs[:-1], strict=True))
        h = self.trunk(*self.tokens(raw))                                        # (1, D)
        codes, prob, embed = self.choose(h, inputs[-1])
        traj = self.decode(h, codes, embed, raw["ego_state"])
        return traj.reshape(1, 1, -1, 3), codes.reshape(1, 1, -1), prob


def greedy_graph(model: nn.Module, normalizer: Normalizer, dims: dict[str, int],
                 example: dict[str, torch.Tensor]) -> bytes:
    """The serialised greedy graph of a loaded VQ-BeT (eval mode), traced on ``example``: the observation
    arrays at batch 1 by name, in the general graph's input order (module docstring)."""
    plan = GreedyPlan(model, normalizer, list(example), dims)
    args = (*example.values(), torch.zeros(1, plan.k))
    buf = io.BytesIO()
    with torch.no_grad(), kernels.only(()), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(plan, args, buf, input_names=[*example, "primary_bias"], output_names=list(OUTPUTS),
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)
    return buf.getvalue()
