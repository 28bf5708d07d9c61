"""The runtime policy: chunked DDIM control with memory-fused gating, deadline and fallback.

:class:`SkillMemoPolicy` implements the control-loop interface sim_bridge and user code call
(duck-typed ``Policy``): ``reset(task, task_tokens)``, ``act(obs) -> action`` one control step at
a time, ``telemetry() -> dict``, plus ``end_episode(success)`` for lifelong use.  Next to
``act()``, as LeRobot has ``predict_action_chunk`` next to ``select_action``,
``predict_action_chunk(obs) -> (Ta, D_act)`` plans one chunk on demand.

Timeline of ``act()`` (``queue`` is a ``collections.deque`` of planned actions)::

    step t0:       act(o_t0): history += o_t0; queue empty -> plan a chunk (below), queue = a_0..a_{Ta-1}
                   return queue.popleft() = a_0                          telemetry: chunk c, step 0
    step t0+j:     act(o):    history += o; return queue.popleft() = a_j  telemetry: chunk c, step j
    step t0+Ta:    queue empty again -> plan chunk c+1 from the history then

    predict_action_chunk(o): history += o; plan a chunk now and return its Ta actions (Ta, D_act);
                   the queue act() executes and the telemetry of its chunk are left as they are.

    observe(o):    history += o, episode record += o; no planning.  A planner that plans ahead
                   in a thread (robot_bridge.planner.AsyncPlanner) calls it on every step, then
                   predict_action_chunk() with no observation plans from that history, and the
                   lifelong insert sees every step, as with act().

Planning one chunk::

    h = encode(last To observations, task tokens)          (1, d)     the query
    memory.remote:     submit retrieve(bank, h, top_n, feature_space, timeout=deadline_s)
                       -> worker thread, hard deadline
    not memory.remote: retrieve(...) inline: an in-process call is a function call, and a
                       worker thread would only double its latency (no deadline applies)
    g = router(h)                                          (1, H, N)  computed while waiting
    wait <= deadline_s for the answer:
        reliable, with values -> g' = lam*g + (1-lam) * mean_n v_n[t'(j)]   (fusion.py)
        unreliable / late / unavailable / rejected / busy -> g' = g  (policy-only gating)
    prefetch (FusionConfig.prefetch, a remote memory): fuse instead the answer to the LAST
                       chunk's query if it is in (aligned Ta steps on), never waiting; the first
                       chunk of an episode waits as above
    w = top-k renormalised g'                              (1, H, N)
    actions = DDIM(h, w)                                   (H, D_act); the first Ta are executed

When the policy is created and the memory answers, the bank is checked: a missing bank or one of
another feature space (another checkpoint) raises :class:`MemoryRejected` (``unknown_bank``,
``feature_space_mismatch``) at once instead of a ``rejected`` on every chunk; a memory that does
not answer yet (a robot started before memd) is logged and the retrievals check it later.

Lifelong inserts store the policy's OWN gates g(h_t) of the executed steps (recomputed after the
episode, exactly as for demonstrations), not the fused g': the memory then never feeds its own
output back into itself, and entries from robots with and without memory stay comparable.

A late answer is dropped (the worker finishes it in the background and its result is ignored;
the server has still counted it as a use);
while one retrieval is still in flight, the next chunk does not queue another ("busy"), so a
hung server can never pile up work or stall the loop.  ``reset()`` abandons a retrieval still in
flight from the last episode (its thread ends with its call's timeout), so the first chunk of
the next episode queries afresh instead of reporting "busy".  ``MemoryUnavailable`` and
``MemoryRejected`` are caught by name, logged with the bank, episode and chunk (rate-limited), and
counted in :attr:`SkillMemoPolicy.counters`.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import hashlib
import logging
import os
import threading
import time
import uuid

import numpy as np
import torch

from skillmemo.protocol.episodes import Episode
from dataclasses import dataclass

from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import Memory
from skillmemo.protocol.schema import RetrievalResult

from .config import FusionConfig
from .fusion import fuse, later_offset, memory_prior
from .memory import episode_segments, insert_segments
from .model import ChunkPlan, EGTSPolicy

log = logging.getLogger(__name__)

STATUSES = ("off", "ok", "unreliable", "late", "busy", "unavailable", "rejected", "error")


def _stamp_done(fut: cf.Future) -> None:
    fut.t1 = time.perf_counter()  # type: ignore[attr-defined]  # when the answer came: a prefetched one is read later


@dataclass
class _Chunk:
    """One planned chunk: its actions and what the memory did for it."""

    actions: np.ndarray  # (Ta, D_act) the actions to execute
    gate: np.ndarray  # (H, N) fused gate g' (or the policy's own g)
    weights: np.ndarray  # (H, N) top-k combine weights
    own: np.ndarray  # (H, N) the policy's own gate g, before fusion
    last: dict  # similarity, reliable, memory_used, status, retrieved_ids, fused_ids


class SkillMemoPolicy:
    """Memory-fused EGTS diffusion policy for a control loop (one robot)."""

    def __init__(self, policy: EGTSPolicy, memory: Memory | None = None, cfg: FusionConfig | None = None, owns_memory: bool = False):
        """``owns_memory``: close ``memory`` in :meth:`close` (for clients this object opened).

        Raises :class:`MemoryRejected` (``unknown_bank``, ``feature_space_mismatch``,
        ``dim_mismatch``) when the memory answers and its bank does not fit this policy.
        """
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
        self._last_log: dict[str, float] = {}
        self._hist_lock = threading.Lock()  # observe() (control thread) vs _plan_chunk (a planner's thread)
        self.counters: collections.Counter = collections.Counter()
        self.latencies_s: collections.deque = collections.deque(maxlen=100_000)  # round trips answered in time
        self.episode_index = -1
        self.reset("", np.zeros(len(pc.task_vocab), np.int64))
        try:
            self._check_bank()
        except BaseException:
            if owns_memory and memory is not None:
                memory.close()
            raise

    # ------------------------------------------------------------------ episode API
    def reset(self, task: str, task_tokens: np.ndarray) -> None:
        tok = self.policy.check_task(task, task_tokens)  # (K,); refuses another env's task numbering by name
        self.task, self.tokens = task, tok
        self._tok_t = torch.from_numpy(tok[None])  # (1, K)
        self._obs_hist: collections.deque = collections.deque(maxlen=self.policy.cfg.obs_steps)
        self._queue: collections.deque = collections.deque()  # planned actions act() still executes
        if self._inflight is not None and not self._inflight.done():
            # A late answer of the last episode: abandon it on its worker (its result is ignored;
            # the thread ends when the call's own timeout does) and query afresh in this episode.
            self._pool.shutdown(wait=False)
            self._pool = None
        self._inflight = None
        self._sent: cf.Future | None = None  # prefetch: the retrieval sent at the last chunk, fused into the next
        self._chunk_gate = None  # (H, N) fused (or own) gate of the current chunk
        self._chunk_weights = None  # (H, N) top-k combine weights
        self._chunk_own = None  # (H, N) the policy's own gate g, before fusion
        self._step_in_chunk = 0
        self._chunk_index = -1
        self._episode_obs: list[np.ndarray] = []
        self._used_ids: set[int] = set()
        self._last = {"similarity": float("nan"), "reliable": False, "memory_used": False, "status": "off",
                      "retrieved_ids": [], "fused_ids": []}
        self.last_timing_ms: dict[str, float] = {}
        self.episode_index += 1
        self.episode_id = f"{self.cfg.robot_id}-{uuid.uuid4().hex[:10]}"

    def act(self, obs: np.ndarray) -> np.ndarray:
        """One control step: (obs_dim,) -> (action_dim,), planning a new chunk every Ta steps."""
        self.observe(obs)
        if not self._queue:
            self._chunk_index += 1
            c = self._plan_chunk()
            self._step_in_chunk = 0
            self._chunk_gate, self._chunk_weights, self._chunk_own = c.gate, c.weights, c.own
            self._last = c.last
            self._queue = collections.deque(c.actions)  # (Ta,) actions of (D_act,)
        else:
            self._step_in_chunk += 1
        return self._queue.popleft()

    def observe(self, obs: np.ndarray) -> None:
        """Record one control step's observation (obs_dim,) without planning: it joins the
        observation history the next chunk is planned from and the episode record that
        :meth:`end_episode` inserts.  :meth:`act` calls it; a planner that plans ahead calls it
        every step and then :meth:`predict_action_chunk` with no observation.  Thread-safe
        against a chunk being planned in another thread."""
        self._episode_obs.append(self._observe(obs))

    def predict_action_chunk(self, obs: np.ndarray | None = None) -> np.ndarray:
        """Plan a fresh chunk now and return its actions (Ta, D_act): from the observation
        history with ``obs`` (obs_dim,) added to it, or, with ``obs=None``, from the history as
        :meth:`observe` and :meth:`act` left it.

        The memory is queried and fused exactly as for :meth:`act` (counters, ``latencies_s``,
        ``last_timing_ms`` and the entries reported by :meth:`end_episode` include it), but the
        actions :meth:`act` still has queued, and :meth:`telemetry` of the chunk it executes, are
        left as they are; an ``obs`` given here joins the history only, not the episode record
        that lifelong inserts use (:meth:`observe` records it there).

        Example (the time of one chunk)::

            pol.reset(task, tokens)
            t = time.perf_counter(); chunk = pol.predict_action_chunk(obs); ms = (time.perf_counter() - t) * 1e3
        """
        if obs is not None:
            self._observe(obs)
        elif not self._obs_hist:
            raise ValueError("predict_action_chunk() with no observation: observe() one first in this episode")
        return self._plan_chunk().actions.copy()

    @property
    def observation_history(self) -> np.ndarray:
        """(To, obs_dim) the observations the next chunk is planned from (a copy)."""
        with self._hist_lock:
            return np.stack(self._obs_hist) if self._obs_hist else np.zeros((0, self.policy.cfg.obs_dim), np.float32)

    @property
    def episode_observations(self) -> np.ndarray:
        """(T, obs_dim) this episode's recorded observations, one per step (what a lifelong insert stores)."""
        if not self._episode_obs:
            return np.zeros((0, self.policy.cfg.obs_dim), np.float32)
        return np.stack(self._episode_obs)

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
            "retrieved_ids": list(self._last["retrieved_ids"]),  # entries the chunk's retrieval returned
            "fused_ids": list(self._last["fused_ids"]),  # those whose gating profiles were fused ([] if none)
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
    def _observe(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float32).reshape(-1)
        if o.shape[0] != self.policy.cfg.obs_dim:
            raise ValueError(f"obs has {o.shape[0]} dims, the policy expects {self.policy.cfg.obs_dim}")
        with self._hist_lock:
            if not self._obs_hist:
                for _ in range(self.policy.cfg.obs_steps):
                    self._obs_hist.append(o)  # pad the start with the first observation
                self._gen.manual_seed(self._episode_seed(o))
            else:
                self._obs_hist.append(o)
        return o

    def _check_bank(self) -> None:
        """Refuse a bank that does not fit this policy, if the memory answers now."""
        if self.memory is None or not self.cfg.use_memory:
            return
        bank = self.cfg.bank
        try:
            banks = self.memory.list_banks(timeout=None)
        except MemoryUnavailable as e:
            log.warning("memory not reachable yet (%s); bank %r is not checked now, retrievals fall back until it answers", e, bank)
            return
        schema = next((b for b in banks if b.name == bank), None)
        if schema is None:
            raise MemoryRejected(
                ErrorCode.UNKNOWN_BANK,
                f"FusionConfig.bank={bank!r} does not exist in the memory (it has {[b.name for b in banks]}); "
                "build it with this checkpoint first (python -m skillmemo.policy_client build-memory) or name another",
            )
        if schema.feature_space != self.feature_space:
            raise MemoryRejected(
                ErrorCode.FEATURE_SPACE_MISMATCH,
                f"bank {bank!r} holds keys of feature space {schema.feature_space!r}, this checkpoint's is "
                f"{self.feature_space!r}: build the bank with this checkpoint, or load the one that built it",
            )
        pc = self.policy.cfg
        if (schema.key_dim, schema.n_experts) != (pc.latent_dim, pc.n_experts):
            raise MemoryRejected(
                ErrorCode.DIM_MISMATCH,
                f"bank {bank!r} has key_dim={schema.key_dim}, n_experts={schema.n_experts}; this checkpoint "
                f"has latent_dim={pc.latent_dim}, n_experts={pc.n_experts}",
            )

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
        timeout = self.cfg.deadline_s if self.cfg.deadline_s > 0 else None  # None: the memory's own default
        return self.memory.retrieve(self.cfg.bank, q, self.cfg.top_n, self.feature_space, self.cfg.delta, timeout=timeout)

    def _prefetching(self) -> bool:
        """Prefetch applies: a remote memory, queried with a deadline."""
        return (self.cfg.prefetch and self.memory is not None and self.cfg.use_memory and self.memory.remote
                and self.cfg.deadline_s > 0)

    def _submit(self, q: np.ndarray):
        """Start a retrieval; returns a future, a finished result, or a status string."""
        if self.memory is None or not self.cfg.use_memory:
            return "off"
        if self.cfg.deadline_s <= 0 or not self.memory.remote:
            return self._collect_now(q)  # inline: no deadline, or an in-process memory
        if self._inflight is not None and not self._inflight.done():
            return "busy"
        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="skillmemo-retrieve")
        t0 = time.perf_counter()
        fut = self._pool.submit(self._call_retrieve, q)
        fut.t0 = t0  # type: ignore[attr-defined]
        fut.add_done_callback(_stamp_done)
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

    def _wait(self, pending, waits: bool = True) -> tuple[str, RetrievalResult | None]:
        """The status and result of ``pending``: a future is waited for until the deadline, or
        with ``waits=False`` (prefetch: sent a chunk ago) taken only if it is already answered."""
        if isinstance(pending, str):
            return pending, None
        if isinstance(pending, RetrievalResult):
            return ("ok" if pending.reliable else "unreliable"), pending
        fut: cf.Future = pending
        if not waits:
            if not fut.done():
                self._log("late", "the retrieval sent at the last chunk has not been answered yet")
                return "late", None
            remaining = 0.0
        else:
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
        self.latencies_s.append(getattr(fut, "t1", time.perf_counter()) - fut.t0)  # type: ignore[attr-defined]
        r = res[0]
        return ("ok" if r.reliable else "unreliable"), r

    @torch.inference_mode()
    def _plan_chunk(self) -> _Chunk:
        """Plan one chunk from the observation history (see the module docstring)."""
        pol = self.policy
        t0 = time.perf_counter()
        with self._hist_lock:
            obs = torch.from_numpy(np.stack(self._obs_hist)[None])  # (1, To, D_obs)
        h = pol.encode(obs, self._tok_t)  # (1, d)
        q = h[0].numpy().copy()  # (d,) this chunk's query
        stale = self._sent is not None  # prefetch: fuse the answer to the last chunk's query, wait for nothing
        pending = self._sent if stale else self._submit(q)
        sent = self._submit(q) if stale else pending  # this chunk's query, for the next chunk
        t1 = time.perf_counter()
        cond = pol.condition(obs, self._tok_t, h)  # (1, cond_dim)
        gate = pol.moe.gate(h)  # probs (1, H, N)
        t2 = time.perf_counter()
        status, res = self._wait(pending, waits=not stale)
        t3 = time.perf_counter()
        # the next chunk fuses this query's answer (a future sent now, or the one just waited for)
        self._sent = sent if self._prefetching() and isinstance(sent, cf.Future) else None
        self.counters[status] += 1
        fused = None
        ids = [int(i) for i in res.ids] if res is not None else []
        if status == "ok" and res is not None and res.values is not None and ids:
            offset = self.cfg.align_offset
            if stale:  # its chunk step Ta is this chunk's step 0
                offset = later_offset(offset, res.values.shape[1], self.horizon, self.action_steps, self.cfg.align)
            prior = memory_prior(res.values, self.horizon, self.cfg.align, offset)  # (H, N)
            fused = fuse(gate.probs, torch.from_numpy(prior), self.cfg.lam)  # (1, H, N)
            self._used_ids.update(ids)
        w = pol.moe.weights_for(gate, fused)  # (1, H, N)
        t4 = time.perf_counter()
        actions = pol.sample(ChunkPlan(h=h, cond=cond, gate=gate), w, self._gen, self.ddim_steps)[0].numpy()  # (H, D_act)
        t5 = time.perf_counter()
        last = {
            "similarity": float(res.mean_similarity) if res is not None else float("nan"),
            "reliable": bool(res.reliable) if res is not None else False,
            "memory_used": fused is not None,
            "status": status,
            "retrieved_ids": ids,
            "fused_ids": ids if fused is not None else [],
        }
        # where the chunk's time went; "encode_submit" holds an inline retrieval (an in-process
        # memory, or deadline_s == 0), "wait" the time blocked on a threaded one (network +
        # server), "fuse" the client-side math
        self.last_timing_ms = {
            "encode_submit": (t1 - t0) * 1e3, "gate": (t2 - t1) * 1e3, "wait": (t3 - t2) * 1e3,
            "fuse": (t4 - t3) * 1e3, "sample": (t5 - t4) * 1e3, "total": (t5 - t0) * 1e3,
        }
        return _Chunk(actions[: self.action_steps], (fused if fused is not None else gate.probs)[0].numpy(),
                      w[0].numpy(), gate.probs[0].numpy(), last)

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
    mode: str | None = None,
    memory: Memory | str | None = None,
    fusion: FusionConfig | dict | None = None,
    **overrides: object,
) -> SkillMemoPolicy:
    """Factory for ``skillmemo-sim eval --policy skillmemo.policy_client.runtime:load_policy``.

    ``ckpt``: checkpoint path.  ``memory``: any :class:`Memory`, or an
    :func:`~skillmemo.client.factory.open_memory` spec (``"local:/dir"``,
    ``"zenoh:tcp/127.0.0.1:7447"``, ``"zenoh:/etc/robot.json5"``), which this policy then opens
    (with ``memory_timeout`` and ``mode``) and closes.  ``connect``: shorthand for
    ``memory="zenoh:<connect>"``.  Without either, memory is off.  ``fusion``: the whole
    :class:`FusionConfig` (or its ``to_dict()``); remaining keyword arguments are FusionConfig
    fields on top of it (``lam``, ``delta``, ``top_n``, ``bank``, ``deadline_s`` ...), as
    ``--policy-arg lam=0.5`` gives them.

    Example::

        pol = load_policy("runs/egts.pt", memory="zenoh:tcp/127.0.0.1:7447", bank="skills", deadline_s=0.01)
        pol = load_policy("runs/egts.pt", memory="local:/srv/bank", fusion=FusionConfig(bank="skills", lam=0.25))
    """
    from skillmemo.client.factory import open_memory

    from .checkpoint import load_checkpoint

    if connect is not None:
        if memory is not None:
            raise ValueError(f"load_policy: give memory={memory!r} or connect={connect!r}, not both")
        memory = f"zenoh:{connect}"
    base = fusion.to_dict() if isinstance(fusion, FusionConfig) else dict(fusion or {})
    cfg = FusionConfig.from_dict({"use_memory": memory is not None} | base | dict(overrides))
    policy, _ = load_checkpoint(ckpt)
    owns = isinstance(memory, (str, os.PathLike))
    if owns:
        memory = open_memory(memory, timeout=memory_timeout, mode=mode)
    elif memory is not None and not isinstance(memory, Memory):
        raise ValueError(f"load_policy: memory={memory!r} must be a Memory or a memory spec string")
    return SkillMemoPolicy(policy, memory, cfg, owns_memory=owns)
