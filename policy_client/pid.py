"""Synergy loss from Partial Information Decomposition, with a differentiable plug-in estimator.

For a pair of experts (A, B) and the task target G::

    L_PID = -[ I({A,B}; G) - I(A; G) - I(B; G) ]          (bits)

Estimator (plug-in over gate distributions)
-------------------------------------------
Each expert i is a binary variable "expert i is active" whose probability at a routing slot m
(one sample and one chunk step) is its gate ``g_i(m)`` in [0, 1].  For a pair (A, B) the slot's
joint activation is taken as conditionally independent given the slot's input::

    q_m(a, b) = g_A(m)^a (1-g_A(m))^(1-a) * g_B(m)^b (1-g_B(m))^(1-b),     a, b in {0, 1}

and the joint with the task id G is the empirical mixture over the M slots of a batch::

    p(a, b, g) = (1/M) * sum_m q_m(a, b) * [G_m = g]                       (2 x 2 x K table)

The three mutual informations are computed exactly from that table (plug-in), in bits, so the
loss is a smooth function of the gates and back-propagates into the router.  Properties:

* deterministic gates reproduce the true discrete MI: XOR (G = A xor B) -> +1 bit synergy term,
  redundant (A = B = G) -> -1 bit, independent -> 0 (up to the plug-in bias ~ 1/M);
* the bracket is the interaction information (synergy minus redundancy in PID terms), which is
  what the paper's formula computes; its sign is not constrained;
* cost O(M * pairs * K); the batch must hold several tasks for the term to be informative
  (with one task, every MI is 0 and so is the loss).

This is the estimator the issue names as an option ("plug-in estimator over gate
distributions"); no separate probe networks are needed.
"""

from __future__ import annotations

import itertools
import math

import torch

_LOG2 = math.log(2.0)


def _mi_bits(joint: torch.Tensor) -> torch.Tensor:
    """MI in bits of a batch of 2-D joint tables (P, X, K) -> (P,)."""
    joint = joint.clamp_min(0)
    px = joint.sum(-1, keepdim=True)  # (P, X, 1)
    pg = joint.sum(-2, keepdim=True)  # (P, 1, K)
    ratio = joint / (px * pg).clamp_min(1e-30)
    terms = torch.where(joint > 0, joint * torch.log(ratio.clamp_min(1e-30)), torch.zeros_like(joint))
    return terms.sum((-2, -1)) / _LOG2


def expert_pairs(n_experts: int) -> list[tuple[int, int]]:
    return list(itertools.combinations(range(n_experts), 2))


def pair_information(
    gates: torch.Tensor, task_ids: torch.Tensor, n_tasks: int, pairs: list[tuple[int, int]] | None = None
) -> dict[str, torch.Tensor]:
    """I({A,B};G), I(A;G), I(B;G) and the synergy term for each expert pair, in bits.

    gates (M, N) in [0, 1] (one routing slot per row; flatten (B, L, N) first), task_ids (M,)
    int64 in [0, n_tasks).  Returns tensors of shape (P,) keyed "joint", "a", "b", "synergy".
    """
    if gates.ndim != 2:
        raise ValueError(f"gates must be (M, N), got {tuple(gates.shape)}")
    m, n = gates.shape
    if task_ids.shape != (m,):
        raise ValueError(f"task_ids must be ({m},), got {tuple(task_ids.shape)}")
    if pairs is None:
        pairs = expert_pairs(n)
    if not pairs:
        z = gates.new_zeros(0)
        return {"joint": z, "a": z, "b": z, "synergy": z}
    ia = torch.tensor([p[0] for p in pairs], dtype=torch.long, device=gates.device)
    ib = torch.tensor([p[1] for p in pairs], dtype=torch.long, device=gates.device)
    g = gates.clamp(0.0, 1.0)
    pa = g[:, ia]  # (M, P)
    pb = g[:, ib]  # (M, P)
    qa = torch.stack([1 - pa, pa], dim=-1)  # (M, P, 2)
    qb = torch.stack([1 - pb, pb], dim=-1)  # (M, P, 2)
    onehot = torch.nn.functional.one_hot(task_ids.long(), n_tasks).to(g.dtype)  # (M, K)
    joint = torch.einsum("mpa,mpb,mk->pabk", qa, qb, onehot) / m  # (P, 2, 2, K)
    i_ab = _mi_bits(joint.reshape(len(pairs), 4, n_tasks))  # (P,)
    i_a = _mi_bits(joint.sum(2))  # (P,)  marginalise b
    i_b = _mi_bits(joint.sum(1))  # (P,)  marginalise a
    return {"joint": i_ab, "a": i_a, "b": i_b, "synergy": i_ab - i_a - i_b}


def pid_synergy_loss(
    gates: torch.Tensor,
    task_ids: torch.Tensor,
    n_tasks: int,
    pairs: list[tuple[int, int]] | None = None,
) -> torch.Tensor:
    """L_PID averaged over expert pairs (scalar, bits).

    gates (B, L, N) or (M, N) pre-fusion probabilities; task_ids (B,) (repeated over L) or (M,).
    """
    if gates.ndim == 3:
        b, l, n = gates.shape
        if task_ids.shape == (b,):
            task_ids = task_ids[:, None].expand(b, l)
        gates = gates.reshape(b * l, n)  # (M, N)
        task_ids = task_ids.reshape(b * l)  # (M,)
    if gates.shape[1] < 2:
        return gates.new_zeros(())
    info = pair_information(gates, task_ids, n_tasks, pairs)
    return -info["synergy"].mean()


class SynergyHeads(torch.nn.Module):
    """Linear task classifiers on expert features: one per expert and one per expert pair (module docstring)."""

    def __init__(self, n_experts: int, dim: int, n_tasks: int, pairs: list[tuple[int, int]] | None = None):
        super().__init__()
        self.pairs = list(pairs) if pairs is not None else expert_pairs(n_experts)
        self.n_tasks = n_tasks
        self.single = torch.nn.ModuleList(torch.nn.Linear(dim, n_tasks) for _ in range(n_experts))
        self.pair = torch.nn.ModuleList(torch.nn.Linear(2 * dim, n_tasks) for _ in self.pairs)

    @staticmethod
    def _ce(head: torch.nn.Linear, x: torch.Tensor, y: torch.Tensor, frozen: bool) -> torch.Tensor:
        w, b = (head.weight.detach(), head.bias.detach()) if frozen else (head.weight, head.bias)
        return torch.nn.functional.cross_entropy(torch.nn.functional.linear(x, w, b), y) / _LOG2  # bits

    def forward(self, feats: torch.Tensor, task_ids: torch.Tensor, pair_idx: list[int] | None = None) -> dict[str, torch.Tensor]:
        """feats (B, N, C) per-expert features, task_ids (B,).  Returns ``"loss"``, the policy's
        L_PID (mean over the pairs; heads frozen), ``"heads"``, the heads' CE loss (features
        detached), and ``"synergy"`` (P,) the estimate per pair, bits."""
        y = task_ids.long()
        p = torch.bincount(y, minlength=self.n_tasks).float() / y.numel()  # (K,)
        h = -(p[p > 0] * p[p > 0].log2()).sum()  # H(G), bits
        idx = range(len(self.pairs)) if pair_idx is None else pair_idx
        used = sorted({e for k in idx for e in self.pairs[k]})
        fd = feats.detach()
        head_loss = sum(self._ce(self.single[e], fd[:, e], y, False) for e in used)
        ce1 = {e: self._ce(self.single[e], feats[:, e], y, True) for e in used}
        syn = []
        for k in idx:
            a, b = self.pairs[k]
            head_loss = head_loss + self._ce(self.pair[k], torch.cat([fd[:, a], fd[:, b]], -1), y, False)
            ce_ab = self._ce(self.pair[k], torch.cat([feats[:, a], feats[:, b]], -1), y, True)
            syn.append(ce1[a] + ce1[b] - ce_ab - h)
        synergy = torch.stack(syn)  # (P,)
        return {"loss": -synergy.mean(), "heads": head_loss, "synergy": synergy.detach()}
