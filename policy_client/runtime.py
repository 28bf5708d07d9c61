"""The runtime policy: chunked DDIM control with memory-fused gating, deadline and fallback.

:class:`SkillMemoPolicy` implements the control-loop interface sim_bridge and user code call
(duck-typed ``Policy``): ``reset(task, task_tokens)``, ``act(obs) -> action`` one control step at
a time, ``telemetry() -> dict``, plus ``end_episode(success)`` for lifelong use.

One chunk (every Ta control steps)::

    h = encode(last To observations, task tokens)          (1, d)     the query
    submit memory.retrieve(bank, h, top_n, feature_space)  -> worker thread, hard deadline
    g = router(h)                                          (1, H, N)  computed while waiting
    wait <= deadline_s for the answer:
        reliable, with values -> g' = lam*g + (1-lam) * mean_n v_n[t'(j)]   (fusion.py)
        unreliable / late / unavailable / rejected / busy -> g' = g  (policy-only gating)
    w = top-k renormalised g'                              (1, H, N)
    actions = DDIM(h, w)                                   (H, D_act); the first Ta are executed

Lifelong inserts store the policy's OWN gates g(h_t) of the executed steps (recomputed after the
episode, exactly as for demonstrations), not the fused g': the memory then never feeds its own
output back into itself, and entries from robots with and without memory stay comparable.

A late answer is dropped (the worker finishes it in the background and its result is ignored;
the server has still counted it as a use);
while one retrieval is still in flight, the next chunk does not queue another ("busy"), so a
hung server can never pile up work or stall the loop.  ``MemoryUnavailable`` and
``MemoryRejected`` are caught by name, logged with the bank, episode and chunk (rate-limited), and
counted in :attr:`SkillMemoPolicy.counters`.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import hashlib
import inspect
import logging
import time
import uuid

import numpy as np
import torch

from skillmemo.protocol.episodes import Episode
from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import Memory
from skillmemo.protocol.schema import RetrievalResult

from .config import FusionConfig
from .fusion import fuse, memory_prior
from .memory import episode_segments, insert_segments
from .model import ChunkPlan, EGTSPolicy

log = logging.getLogger(__name__)

STATUSES = ("off", "ok", "unreliable", "late", "busy", "unavailable", "rejected", "error")


class SkillMemoPolicy:
    """Memory-fused EGTS diffusion policy for a control loop (one robot)."""

    def __init__(self, policy: EGTSPolicy, memory: Memory | None = None, cfg: FusionConfig | None = None, owns_memory: bool = False):
        """``owns_memory``: close ``memory`` in :meth:`close` (for clients this object opened)."""
        self.policy = policy.eval()
        self.memory = memory
        self.owns_memory = owns_memory
        self.cfg = cfg or FusionConfig()
        pc = policy.cfg
        self.horizon = pc.horizon
        self.action_steps = self.cfg.action_steps or pc.action_steps
        if self.action_steps > self.horizon:
            raise ValueError(f"FusionConfig.action_steps={self.action_steps} must be <= horizon={self.horizon}")
        self.ddim_steps = self.cfg.ddim_steps or pc.ddim_steps
        self.feature_space = policy.feature_space()
        self._gen = torch.Generator().manual_seed(self.cfg.seed)
        self._pool: cf.ThreadPoolExecutor | None = None
        self._inflight: cf.Future | None = None
        self._retrieve_takes_timeout = False
        if memory is not None:
            try:
                self._retrieve_takes_timeout = "timeout" in inspect.signature(memory.retrieve).parameters
            except (TypeError, ValueError):
                self._retrieve_takes_timeout = False
        self._last_log: dict[str, float] = {}
        self.counters: collections.Counter = collections.Counter()
        self.latencies_s: collections.deque = collections.deque(maxlen=100_000)  # round trips answered in time
        self.episode_index = -1
        self.reset("", np.zeros(len(pc.task_vocab), np.int64))

    # ------------------------------------------------------------------ episode API
    def reset(self, task: str, task_tokens: np.ndarray) -> None:
        tok = np.asarray(task_tokens, dtype=np.int64).reshape(-1)
        if tok.shape[0] != len(self.policy.cfg.task_vocab):
            raise ValueError(f"task_tokens {tok.tolist()} must have {len(self.policy.cfg.task_vocab)} slots")
        self.task, self.tokens = task, tok
        self._tok_t = torch.from_numpy(tok[None])  # (1, K)
        self._obs_hist: collections.deque = collections.deque(maxlen=self.policy.cfg.obs_steps)
        self._queue: list[np.ndarray] = []
        self._chunk_gate = None  # (H, N) fused (or own) gate of the current chunk
        self._chunk_weights = None  # (H, N) top-k combine weights
        self._chunk_own = None  # (H, N) the policy's own gate g, before fusion
        self._step_in_chunk = 0
        self._chunk_index = -1
        self._episode_obs: list[np.ndarray] = []
        self._used_ids: set[int] = set()
        self._last = {"similarity": float("nan"), "reliable": False, "memory_used": False, "status": "off"}
        self.last_timing_ms: dict[str, float] = {}
        self.episode_index += 1
        self.episode_id = f"{self.cfg.robot_id}-{uuid.uuid4().hex[:10]}"

    def act(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float32).reshape(-1)
        if o.shape[0] != self.policy.cfg.obs_dim:
            raise ValueError(f"obs has {o.shape[0]} dims, the policy expects {self.policy.cfg.obs_dim}")
        if not self._obs_hist:
            for _ in range(self.policy.cfg.obs_steps):
                self._obs_hist.append(o)  # pad the start with the first observation
            self._gen.manual_seed(self._episode_seed(o))
        else:
            self._obs_hist.append(o)
        self._episode_obs.append(o)
        if not self._queue:
            self._plan_chunk()
        else:
            self._step_in_chunk += 1
        return self._queue.pop(0)

    def telemetry(self) -> dict:
        j = min(self._step_in_chunk, self.horizon - 1)
        n = self.policy.cfg.n_experts
        gates = self._chunk_gate[j].copy() if self._chunk_gate is not None else np.full(n, np.nan, np.float32)
        weights = self._chunk_weights[j].copy() if self._chunk_weights is not None else np.full(n, np.nan, np.float32)
        own = self._chunk_own[j].copy() if self._chunk_own is not None else np.full(n, np.nan, np.float32)
        return {
            "gates": gates,  # (N,) fused gate g' (or the policy's own g) of the current step
            "weights": weights,  # (N,) top-k renormalised combine weights actually used
            "policy_gates": own,  # (N,) the policy's own gate g before fusion
            "similarity": float(self._last["similarity"]),
            "reliable": bool(self._last["reliable"]),
            "memory_used": bool(self._last["memory_used"]),
            "memory_status": self._last["status"],
            "chunk": self._chunk_index,
            "step_in_chunk": self._step_in_chunk,
            "chunk_ms": float(self.last_timing_ms.get("total", float("nan"))),  # planning time of the chunk
        }

    def end_episode(self, success: bool) -> dict:
        """Lifelong use: report the outcome for the entries used; insert the episode's segments.

        Returns {"feedback": entries found or None, "inserted": ids}.  Memory errors are logged
        and reported as None / [] — never raised.
        """
        out: dict = {"feedback": None, "inserted": []}
        if self.memory is None or not self.cfg.use_memory:
            return out
        if self.cfg.report_feedback and self._used_ids:
            try:
                out["feedback"] = self.memory.feedback(self.cfg.bank, sorted(self._used_ids), bool(success))
            except (MemoryUnavailable, MemoryRejected) as e:
                self._log("feedback", f"feedback of {len(self._used_ids)} entries failed: {e}")
        if success and self.cfg.insert_on_success and self._episode_obs:
            try:
                out["inserted"] = self._insert_episode()
            except (MemoryUnavailable, MemoryRejected) as e:
                self._log("insert", f"lifelong insert failed: {e}")
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        if self.owns_memory and self.memory is not None:
            self.memory.close()
            self.memory = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ internals
    def _episode_seed(self, first_obs: np.ndarray) -> int:
        """Sampling noise seed of an episode: from FusionConfig.seed, the task tokens and the first
        observation, so an episode's actions do not depend on which episodes ran before it in
        this process (evaluations split over workers stay reproducible)."""
        h = hashlib.sha256()
        h.update(str(self.cfg.seed).encode())
        h.update(self.tokens.tobytes())
        h.update(np.ascontiguousarray(first_obs, dtype=np.float32).tobytes())
        return int.from_bytes(h.digest()[:8], "little") & ((1 << 63) - 1)

    def _log(self, status: str, msg: str) -> None:
        now = time.monotonic()
        if now - self._last_log.get(status, -1e9) >= self.cfg.log_every_s:
            self._last_log[status] = now
            log.warning(
                "memory %s (bank %r, robot %r, episode %s, chunk %d): %s",
                status, self.cfg.bank, self.cfg.robot_id, self.episode_id, self._chunk_index, msg,
            )

    def _call_retrieve(self, q: np.ndarray) -> list[RetrievalResult]:
        kw = {"timeout": self.cfg.deadline_s} if (self._retrieve_takes_timeout and self.cfg.deadline_s > 0) else {}
        return self.memory.retrieve(self.cfg.bank, q, self.cfg.top_n, self.feature_space, self.cfg.delta, **kw)

    def _submit(self, q: np.ndarray):
        """Start a retrieval; returns a future, a finished result, or a status string."""
        if self.memory is None or not self.cfg.use_memory:
            return "off"
        if self.cfg.deadline_s <= 0:
            return self._collect_now(q)
        if self._inflight is not None and not self._inflight.done():
            return "busy"
        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="skillmemo-retrieve")
        t0 = time.perf_counter()
        fut = self._pool.submit(self._call_retrieve, q)
        fut.t0 = t0  # type: ignore[attr-defined]
        self._inflight = fut
        return fut

    def _collect_now(self, q: np.ndarray):
        t0 = time.perf_counter()
        try:
            res = self._call_retrieve(q)
        except MemoryUnavailable as e:
            self._log("unavailable", str(e))
            return "unavailable"
        except MemoryRejected as e:
            self._log("rejected", str(e))
            return "rejected"
        self.latencies_s.append(time.perf_counter() - t0)
        return res[0]

    def _wait(self, pending) -> tuple[str, RetrievalResult | None]:
        if isinstance(pending, str):
            return pending, None
        if isinstance(pending, RetrievalResult):
            return ("ok" if pending.reliable else "unreliable"), pending
        fut: cf.Future = pending
        remaining = self.cfg.deadline_s - (time.perf_counter() - fut.t0)  # type: ignore[attr-defined]
        try:
            res = fut.result(timeout=max(remaining, 0.0))
        except cf.TimeoutError:
            self._log("late", f"no answer within the {self.cfg.deadline_s * 1e3:.1f} ms deadline")
            return "late", None
        except MemoryUnavailable as e:
            self._log("unavailable", str(e))
            return "unavailable", None
        except MemoryRejected as e:
            self._log("rejected", str(e))
            return "rejected", None
        except (OSError, RuntimeError, ValueError) as e:  # a transport bug must not stop the robot
            self._log("error", f"{type(e).__name__}: {e}")
            return "error", None
        self.latencies_s.append(time.perf_counter() - fut.t0)  # type: ignore[attr-defined]
        r = res[0]
        return ("ok" if r.reliable else "unreliable"), r

    @torch.inference_mode()
    def _plan_chunk(self) -> None:
        self._chunk_index += 1
        self._step_in_chunk = 0
        pol = self.policy
        t0 = time.perf_counter()
        obs = torch.from_numpy(np.stack(self._obs_hist)[None])  # (1, To, D_obs)
        h = pol.encode(obs, self._tok_t)  # (1, d)
        pending = self._submit(h[0].numpy().copy())
        t1 = time.perf_counter()
        cond = h if pol.task is None else torch.cat([h, pol.task(self._tok_t)], dim=-1)
        gate = pol.moe.gate(h)  # probs (1, H, N)
        t2 = time.perf_counter()
        status, res = self._wait(pending)
        t3 = time.perf_counter()
        self.counters[status] += 1
        fused = None
        if status == "ok" and res is not None and res.values is not None and len(res.ids):
            prior = memory_prior(res.values, self.horizon, self.cfg.align)  # (H, N)
            fused = fuse(gate.probs, torch.from_numpy(prior), self.cfg.lam)  # (1, H, N)
            self._used_ids.update(int(i) for i in res.ids)
        w = pol.moe.weights_for(gate, fused)  # (1, H, N)
        t4 = time.perf_counter()
        actions = pol.sample(ChunkPlan(h=h, cond=cond, gate=gate), w, self._gen, self.ddim_steps)[0].numpy()  # (H, D_act)
        t5 = time.perf_counter()
        self._chunk_gate = (fused if fused is not None else gate.probs)[0].numpy()
        self._chunk_weights = w[0].numpy()
        self._chunk_own = gate.probs[0].numpy()
        self._last = {
            "similarity": float(res.mean_similarity) if res is not None else float("nan"),
            "reliable": bool(res.reliable) if res is not None else False,
            "memory_used": fused is not None,
            "status": status,
        }
        # where the chunk's time went; "submit" holds an inline retrieval (deadline_s == 0),
        # "wait" the time blocked on a threaded one (network + server), "fuse" the client-side math
        self.last_timing_ms = {
            "encode_submit": (t1 - t0) * 1e3, "gate": (t2 - t1) * 1e3, "wait": (t3 - t2) * 1e3,
            "fuse": (t4 - t3) * 1e3, "sample": (t5 - t4) * 1e3, "total": (t5 - t0) * 1e3,
        }
        self._queue = [a for a in actions[: self.action_steps]]

    def _insert_episode(self) -> list[int]:
        schema = next((b for b in self.memory.list_banks() if b.name == self.cfg.bank), None)
        if schema is None:
            self._log("insert", f"bank {self.cfg.bank!r} does not exist; nothing inserted")
            return []
        L = self.cfg.segment_len or schema.segment_len
        obs = np.stack(self._episode_obs)  # (T, D_obs)
        ep = Episode(
            obs=obs,
            action=np.zeros((obs.shape[0], self.policy.cfg.action_dim), np.float32),
            task=self.task,
            task_tokens=self.tokens,
            success=True,
            timestamps=np.arange(obs.shape[0], dtype=np.float64),
            episode_id=self.episode_id,
        )
        seg = episode_segments(self.policy, ep, L, L, self.cfg.robot_id)
        if seg.keys.shape[0] == 0:
            return []
        return insert_segments(self.memory, self.cfg.bank, self.feature_space, seg)


def load_policy(
    ckpt: str,
    connect: str | None = None,
    memory_timeout: float = 1.0,
    mode: str = "client",
    memory: Memory | None = None,
    **fusion: object,
) -> SkillMemoPolicy:
    """Factory for ``skillmemo-sim eval --policy skillmemo.policy_client.runtime:load_policy``.

    ``ckpt``: checkpoint path.  ``connect``: a memd endpoint (e.g. ``tcp/127.0.0.1:7447``) to use
    a remote memory through :class:`~skillmemo.protocol.client.MemoryClient`; or pass ``memory``
    (any :class:`Memory`).  Without either, memory is off.  Remaining keyword arguments are
    :class:`FusionConfig` fields (``lam``, ``delta``, ``top_n``, ``bank``, ``deadline_s`` ...).
    """
    from .checkpoint import load_checkpoint

    policy, _ = load_checkpoint(ckpt)
    owns = False
    if memory is None and connect is not None:
        from skillmemo.protocol.client import MemoryClient

        memory, owns = MemoryClient(connect, mode=mode, timeout=memory_timeout), True
    cfg = FusionConfig(**({"use_memory": memory is not None} | dict(fusion)))  # type: ignore[arg-type]
    return SkillMemoPolicy(policy, memory, cfg, owns_memory=owns)
