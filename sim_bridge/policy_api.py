"""The interface any policy implements to be run by sim_bridge (evaluation, collection, viewing).

::

    policy.reset(task, task_tokens)       once per episode, before the first act()
    loop every control step:
        action = policy.act(obs)          (obs_dim,) -> (action_dim,); the policy chunks internally
        tel = policy.telemetry()          optional: what happened inside the last act()
    policy.end_episode(success)           optional: lifelong insert and outcome feedback
    policy.close()                        optional: called by ``skillmemo-sim eval`` at the end

``telemetry()`` may return any of (all optional; extra keys are kept in recordings):

* ``"gates"``: (N,) float, the gate weights of the N experts used for this step's action;
* ``"similarity"``: float, the mean retrieval similarity of the chunk's memory query;
* ``"reliable"``: bool, whether the memory passed the reliability check;
* ``"weights"``: (N,) float, the top-k renormalised combine weights;
* ``"memory_used"``: bool, whether fused gates were applied (False on fallback).

Recordings store telemetry as strict JSON (arrays as lists, NaN as null).

A checkpoint loader plugs into ``skillmemo-sim eval --policy module:factory``: the factory is
called as ``factory(**policy_args)`` (``--policy-arg key=value`` pairs, values parsed as JSON
where possible) and returns a :class:`Policy`.
"""

from __future__ import annotations

import importlib
import json
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    def reset(self, task: str, task_tokens: np.ndarray) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


def policy_telemetry(policy: Any) -> dict:
    """The policy's telemetry for the last step, or ``{}`` when it has none."""
    fn = getattr(policy, "telemetry", None)
    if fn is None:
        return {}
    tel = fn()
    return dict(tel) if tel else {}


def parse_policy_args(pairs: list[str] | None) -> dict[str, Any]:
    """``["ckpt=run/model.pt", "lam=0.5"]`` -> ``{"ckpt": "run/model.pt", "lam": 0.5}``."""
    out: dict[str, Any] = {}
    for item in pairs or []:
        if "=" not in item:
            raise ValueError(f"policy argument {item!r} is not key=value")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def load_policy(spec: str, **kwargs: Any) -> Policy:
    """``"expert"`` (the scripted expert) or ``"package.module:factory"`` called with ``kwargs``."""
    if spec == "expert":
        from .expert import ScriptedExpert

        return ScriptedExpert(**kwargs)
    if ":" not in spec:
        raise ValueError(f"policy {spec!r}: use 'expert' or 'package.module:factory'")
    mod_name, fn_name = spec.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"policy {spec!r}: cannot import module {mod_name!r}: {e}") from e
    factory = getattr(mod, fn_name, None)
    if factory is None or not callable(factory):
        raise ValueError(f"policy {spec!r}: module {mod_name!r} has no callable {fn_name!r}")
    policy = factory(**kwargs)
    if not isinstance(policy, Policy):
        raise TypeError(f"policy {spec!r}: factory returned {type(policy).__name__}, which lacks reset(task, task_tokens) / act(obs)")
    return policy
