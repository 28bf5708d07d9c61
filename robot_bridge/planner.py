"""An asynchronous chunk planner: the policy plans the next chunk while the current one executes,
so ``act()`` never waits for planning after an episode's first chunk.

:class:`AsyncPlanner` wraps any policy with ``predict_action_chunk(obs) -> (Ta, D_act)``
(``SkillMemoPolicy`` has it: encode, memory query sent as soon as the key is known, fusion,
DDIM sampling) and is itself a ``Policy`` for the rollout loop.  Timeline, Ta actions per chunk,
``lead`` steps of look-ahead ("auto": the slowest of the last 8 plans in control periods,
plus one; an int fixes it; None is Ta // 2)::

    act(o_0)           no chunk yet: plan chunk 0 from o_0 now (the arm is still; reset gave the time)
    act(o_k)           return the next action of the current chunk
                       when lead actions are left: submit predict_action_chunk(o_k) to the
                       planner thread (the memory round trip and sampling run there)
    current exhausted: next chunk ready   -> switch; its age = now - time of o_k, recorded
                       not ready (late)   -> return hold_action(last action), counted "late";
                                             the late chunk starts at its first action when it comes

A late chunk is not trimmed: the tabletop's actions are deltas, so dropping "expired" ones would
lose motion instead of time.  ``hold_action`` keeps the gripper command (dimension
``keep_dims``) and zeroes the deltas.

A policy with ``observe(obs)`` (``SkillMemoPolicy`` has it) is handed every step's observation
in ``act()``, and then plans with ``predict_action_chunk()`` from the history so built: its
observation history holds the last steps, not one observation per chunk, and its episode
record (what a lifelong insert stores on success) every step.  A policy without ``observe``
gets the planning observation in ``predict_action_chunk(obs)``, one per chunk.  Telemetry per
step: ``late_steps``, ``chunk_age_ms`` (when a chunk's first action is applied), ``plan_ms``,
``memory_status`` (from the policy's counters).
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import time
from typing import Any, Callable

import numpy as np

log = logging.getLogger(__name__)


def hold_deltas(keep_dims: tuple[int, ...] = (4,)) -> Callable[[np.ndarray], np.ndarray]:
    """A hold action for delta control: zeros, except ``keep_dims`` copied from the last action."""
    def hold(last: np.ndarray) -> np.ndarray:
        out = np.zeros_like(last)
        for d in keep_dims:
            out[d] = last[d]
        return out
    return hold


class AsyncPlanner:
    """Plan chunks ahead in a thread; see the module docstring."""

    def __init__(self, policy: Any, *, lead: int | str | None = "auto", hold_action: Callable[[np.ndarray], np.ndarray] | None = None,
                 owns_policy: bool = True):
        if not callable(getattr(policy, "predict_action_chunk", None)):
            raise TypeError(f"AsyncPlanner needs a policy with predict_action_chunk(obs); {type(policy).__name__} has none")
        self.policy = policy
        observe = getattr(policy, "observe", None)
        self._observe = observe if callable(observe) else None  # every step's observation, when the policy takes it
        self.lead = lead
        self.hold_action = hold_action or hold_deltas()
        self.owns_policy = owns_policy
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="skillmemo-planner")
        self.counters: collections.Counter = collections.Counter()
        self.chunk_ages_s: list[float] = []
        self.plan_s: list[float] = []
        self._reset_state()

    def _reset_state(self) -> None:
        self._t_act: float | None = None
        self._periods: collections.deque = collections.deque(maxlen=50)  # s between act() calls
        self._chunk: collections.deque = collections.deque()
        self._pending: cf.Future | None = None
        self._last: np.ndarray | None = None
        self._tel: dict = {}

    def reset(self, task: str, task_tokens: np.ndarray) -> None:
        if self._pending is not None:
            self._pending.cancel()
            try:
                self._pending.result(timeout=30.0)  # a plan in flight belongs to the last episode: let it finish
            except (cf.CancelledError, cf.TimeoutError):
                pass
        self._reset_state()
        self.policy.reset(task, task_tokens)

    def _plan(self, obs: np.ndarray) -> tuple[np.ndarray, float, float, str]:
        """In the planner thread: (actions (Ta, D), time of the observation, seconds taken, memory status)."""
        t_obs = time.monotonic()
        before = dict(getattr(self.policy, "counters", {}) or {})
        # an observing policy plans from the history act() gave it, else from this observation
        chunk = self.policy.predict_action_chunk() if self._observe is not None else self.policy.predict_action_chunk(obs)
        acts = np.asarray(chunk, dtype=np.float32)  # (Ta, D_act)
        after = dict(getattr(self.policy, "counters", {}) or {})
        status = next((k for k, v in after.items() if v != before.get(k, 0)), "")
        return acts, t_obs, time.monotonic() - t_obs, status

    def _take(self, result) -> None:
        acts, t_obs, dt, status = result
        age = time.monotonic() - t_obs
        self.chunk_ages_s.append(age)
        self.plan_s.append(dt)
        self.counters["chunks"] += 1
        if status:
            self.counters[f"memory_{status}"] += 1
        self._chunk = collections.deque(acts)
        self._lead = self._choose_lead(len(acts))
        self._tel = {"chunk_age_ms": age * 1e3, "plan_ms": dt * 1e3, "memory_status": status}

    def _choose_lead(self, ta: int) -> int:
        """Steps before a chunk's end at which the next is planned: fixed, Ta // 2 (None), or
        "auto": the slowest of the last 8 plans in act() periods, plus one, within [1, Ta - 1]."""
        if isinstance(self.lead, int):
            return self.lead
        if self.lead is None or not self._periods or not self.plan_s:
            return max(1, ta // 2)
        period = float(np.median(self._periods))
        need = int(np.ceil(max(self.plan_s[-8:]) / max(period, 1e-3))) + 1
        return int(min(max(1, need), max(1, ta - 1)))

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if self._observe is not None:
            self._observe(obs)
        now = time.monotonic()
        if self._t_act is not None:
            self._periods.append(now - self._t_act)
        self._t_act = now
        tel: dict = {"late_steps": self.counters["late"]}
        if not self._chunk:
            if self._pending is None and self._last is None:  # the episode's first chunk
                self._take(self._plan(obs))
                self.counters["first_sync"] += 1
            elif self._pending is not None and self._pending.done():
                self._take(self._pending.result())
                self._pending = None
            else:
                if self._pending is None:
                    self._pending = self._pool.submit(self._plan, obs)
                self.counters["late"] += 1
                a = self.hold_action(self._last)
                self._last = a
                self._tel = {**tel, "late": True, "late_steps": self.counters["late"]}
                return a
            tel.update(self._tel)
        a = self._chunk.popleft()
        if len(self._chunk) <= self._lead and self._pending is None:
            self._pending = self._pool.submit(self._plan, obs)
        self._last = a
        self._tel = tel
        return a

    def wait_plan(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the chunk being planned; True when none is left in flight."""
        if self._pending is None:
            return True
        try:
            self._pending.result(timeout=timeout)
        except cf.TimeoutError:
            return False
        return True

    def telemetry(self) -> dict:
        inner = getattr(self.policy, "telemetry", None)
        base = dict(inner()) if callable(inner) else {}
        return {**base, **self._tel}

    def end_episode(self, success: bool) -> Any:
        fn = getattr(self.policy, "end_episode", None)
        return fn(success) if callable(fn) else None

    def report(self) -> dict:
        """Counts and chunk ages (ms) over this planner's life."""
        ages = np.asarray(self.chunk_ages_s[1:] if len(self.chunk_ages_s) > 1 else self.chunk_ages_s) * 1e3
        plan = np.asarray(self.plan_s) * 1e3
        pct = (lambda x, q: float(np.percentile(x, q)) if x.size else float("nan"))
        return {**{k: int(v) for k, v in self.counters.items()},
                "chunk_age_ms_p50": pct(ages, 50), "chunk_age_ms_p99": pct(ages, 99),
                "plan_ms_p50": pct(plan, 50), "plan_ms_p99": pct(plan, 99)}

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self.owns_policy and callable(getattr(self.policy, "close", None)):
            self.policy.close()
