"""Routing objectives that give the router a reason to carry the task (``TrainConfig.route_info``).

Why the PID term alone does not: every mutual information involving the gate G is >= 0 and
is 0 whenever the gate distribution is the same for every task, so task-independent routing is
a stationary set of ``L_PID`` (measured in the probe: router gradient 8.4e-8 at init, against
0.61 for load balancing).  Two terms that reward routing by task-token slot instead:

``plugin``: minus the plug-in information between the gate and each token slot s (object,
receptacle, ...), the gate read as a soft assignment of each routing slot m (one sample and one
chunk position) to an expert::

    p_s(e, v) = (1/M) * sum_m g_m(e) * [tok_s(m) = v]          (N x V_s table)
    L = - sum_s min(I_s(E; V_s), cap)                            bits

I is 0 with a zero gradient at exact independence, but it is a maximum-seeking term on an
unstable point: any dependence the router already has (h carries the tokens) grows, so it
breaks the symmetry within a few hundred steps in the probe.  The cap stops the push at a given
number of bits per slot (at weight 0.1 and no cap the probe overshot to a one-hot task lookup).

``variational``: a linear head per slot predicts tok_s from the gate at each chunk position,
``q_s(v | g) = softmax(W_s g + b_s)``; the Barber-Agakov bound ``I_s >= H(V_s) - CE_s`` then has a
first-order gradient even at independence (``dCE/dg = W_s^T (q - onehot)``), and head and router
minimise the same CE::

    L = - sum_s min(H(V_s) - CE_s, cap)                          bits

Both use the pre-fusion gate (B, H, N) and the batch's task tokens (B, K).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

_LOG2 = math.log(2.0)


def _flatten(gates: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """gates (B, H, N) or (M, N), tokens (B, K) or (M, K) -> (M, N), (M, K) with the tokens repeated over H."""
    if gates.ndim == 3:
        b, l, n = gates.shape
        if tokens.shape[0] != b:
            raise ValueError(f"tokens {tuple(tokens.shape)} do not match gates {tuple(gates.shape)}")
        return gates.reshape(b * l, n), tokens[:, None, :].expand(b, l, tokens.shape[1]).reshape(b * l, -1)
    if gates.ndim != 2 or tokens.shape[0] != gates.shape[0]:
        raise ValueError(f"gates must be (B, H, N) or (M, N) matching tokens, got {tuple(gates.shape)}, {tuple(tokens.shape)}")
    return gates, tokens


def slot_information(gates: torch.Tensor, tokens: torch.Tensor, vocab: tuple[int, ...]) -> torch.Tensor:
    """Plug-in I(expert; token slot s) in bits for every slot, (K,); differentiable in ``gates``.

    gates (B, H, N) or (M, N) rows on the simplex; tokens (B, K) or (M, K) int64, slot s in [0, vocab[s]).
    """
    g, tok = _flatten(gates, tokens)  # (M, N), (M, K)
    m = g.shape[0]
    out = []
    for s, v in enumerate(vocab):
        onehot = F.one_hot(tok[:, s].long(), v).to(g.dtype)  # (M, V)
        joint = g.t() @ onehot / m  # (N, V)
        pe = joint.sum(1, keepdim=True)  # (N, 1)
        pv = joint.sum(0, keepdim=True)  # (1, V)
        ratio = joint / (pe * pv).clamp_min(1e-30)
        terms = torch.where(joint > 0, joint * torch.log(ratio.clamp_min(1e-30)), torch.zeros_like(joint))
        out.append(terms.sum() / _LOG2)
    return torch.stack(out)  # (K,)


def slot_entropy_bits(tokens: torch.Tensor, vocab: tuple[int, ...]) -> torch.Tensor:
    """Empirical H(tok_s) in bits per slot, (K,), of tokens (M, K)."""
    out = []
    for s, v in enumerate(vocab):
        p = torch.bincount(tokens[:, s].long(), minlength=v).double() / tokens.shape[0]  # (V,)
        p = p[p > 0]
        out.append(-(p * p.log2()).sum())
    return torch.stack(out).float()


class SlotHeads(nn.Module):
    """The variational term's heads: one linear classifier per token slot on a gate row (N,)."""

    def __init__(self, n_experts: int, vocab: tuple[int, ...]):
        super().__init__()
        self.vocab = tuple(int(v) for v in vocab)
        self.heads = nn.ModuleList(nn.Linear(n_experts, v) for v in self.vocab)

    def bound_bits(self, gates: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """H(V_s) - CE_s in bits per slot, (K,): a lower bound of I(gate; slot s) (in expectation)."""
        g, tok = _flatten(gates, tokens)  # (M, N), (M, K)
        h = slot_entropy_bits(tok, self.vocab)  # (K,)
        ce = torch.stack([F.cross_entropy(head(g), tok[:, s].long()) / _LOG2 for s, head in enumerate(self.heads)])  # (K,)
        return h.to(ce.dtype) - ce


def route_info_loss(kind: str, gates: torch.Tensor, tokens: torch.Tensor, vocab: tuple[int, ...],
                    heads: SlotHeads | None = None, cap: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, per-slot information estimate in bits (K,)) of ``TrainConfig.route_info`` = ``kind``.

    loss = -sum_s min(I_s, cap) (no cap when ``cap`` is 0); gates (B, H, N), tokens (B, K).
    """
    if kind == "plugin":
        info = slot_information(gates, tokens, vocab)  # (K,)
    elif kind == "variational":
        if heads is None:
            raise ValueError("route_info='variational' needs its SlotHeads")
        info = heads.bound_bits(gates, tokens)  # (K,)
    else:
        raise ValueError(f"route_info={kind!r} must be 'plugin' or 'variational'")
    capped = info.clamp(max=cap) if cap > 0 else info
    return -capped.sum(), info.detach()


class RouteInfoSchedule:
    """When the route-info term is on, and its weight: off before ``start`` steps and (if
    ``plateau`` > 0) until the MSE's EMA fell by less than ``plateau`` (relative) over the last
    ``window`` steps; then a linear ramp over ``ramp`` steps to ``weight``.  Once on it stays on.

    Example::

        sch = RouteInfoSchedule(0.03, start=200, plateau=0.02, window=200, ramp=100)
        w = sch.update(step, float(mse))     # 0.0 until warm, then up to 0.03
    """

    def __init__(self, weight: float, start: int = 0, plateau: float = 0.0, window: int = 200, ramp: int = 0):
        self.weight, self.start, self.plateau, self.window, self.ramp = weight, start, plateau, window, ramp
        self.on_step: int | None = None
        self._ema: float | None = None
        self._hist: list[float] = []  # EMA per step, the last ``window`` + 1

    def update(self, step: int, mse: float) -> float:
        self._ema = mse if self._ema is None else 0.98 * self._ema + 0.02 * mse
        self._hist.append(self._ema)
        if len(self._hist) > self.window + 1:
            self._hist.pop(0)
        if self.on_step is None and step >= self.start:
            levelled = self.plateau <= 0 or (
                len(self._hist) > self.window and self._hist[0] - self._hist[-1] < self.plateau * self._hist[0])
            if levelled:
                self.on_step = step
        if self.on_step is None:
            return 0.0
        if self.ramp <= 0:
            return self.weight
        return self.weight * min(1.0, (step - self.on_step + 1) / self.ramp)
