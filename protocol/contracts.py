"""The contracts between an environment, a policy and the code that runs them (numpy only).

sim_bridge's pybullet tabletop implements :class:`ManipulationEnv`; so can a user's own simulator
or a real robot driver.  A SkillMemo policy, the scripted expert or a user's controller implements
:class:`Policy`.  :func:`skillmemo.protocol.rollout.run_episode` runs one against the other.

Timeline of one episode at ``control_hz``::

    env.set_task(task)                    optional: choose the instruction (takes effect at reset)
    obs = env.reset(seed, options)        -> (obs_dim,) float32
    policy.reset(env.task, env.task_tokens)
    loop until step.done (or max_steps):
        action = policy.act(obs)          (obs_dim,) -> (action_dim,) float32; the policy chunks internally
        tel = policy.telemetry()          optional: what happened inside the last act()
        step = env.step(action)           -> StepResult(obs', done, success, info)
        obs = step.obs
    policy.end_episode(step.success)      optional: lifelong insert and outcome feedback
    policy.close(); env.close()           when the caller is done with them

**How an episode's initial state is chosen.**  ``reset(seed)`` makes the episode a function of one
int: the same seed gives the same layout, so methods meet the same scenes.  An environment whose
layouts are objects (a scene description, a recorded real-world setup) takes them through
``options``, a mapping of environment-specific keys, as Gymnasium's ``reset(seed=, options=)``
does: ``reset(seed, options={"layout": layout})``.  The seed still drives whatever the options
leave random.  An environment must reject keys it does not know (``ValueError`` naming them).
The rollout loop passes ``options`` only when the caller gave some, so an environment with a
plain ``reset(seed)`` conforms as long as nobody asks it for a layout.

**Tasks.**  ``task`` is the instruction string and ``task_tokens`` its (K,) int64 tokens (one per
slot of the instruction, see :mod:`skillmemo.protocol.episodes`).  An environment that can run
more than one task has ``set_task(task: str)``, which accepts the task names the environment
documents (for the tabletop ``"lemon->bowl"`` or ``"put lemon in bowl"``) and takes effect at the
next reset; ``skillmemo-sim collect/eval --tasks a,b`` call it with each name.

**Optional attributes** read by the tools when present: ``obs_names`` / ``action_names``
(sequences of ``obs_dim`` / ``action_dim`` strings, recorded in episode metadata) and
``config`` (with ``to_dict()``, recorded as ``env_config``).

**Factories.**  Environments, policies and demonstrators plug into ``skillmemo-sim`` as
``package.module:factory`` specs (or the name of an entry point in the tool's group, e.g.
``skillmemo.envs``), loaded by :func:`load_factory` and called with ``key=value`` arguments
parsed by :func:`parse_factory_args` (values are JSON where they parse, strings otherwise).
:class:`FactorySpec` carries a spec and its arguments to worker processes.

Example (runs as is)::

    from skillmemo.protocol.contracts import load_factory, parse_factory_args
    make = load_factory("builtins:dict")
    assert make(**parse_factory_args(["a=1", "b=x"])) == {"a": 1, "b": "x"}
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np


# ------------------------------------------------------------------------------------------ env
@dataclass
class StepResult:
    obs: np.ndarray  # (obs_dim,) float32, observation after the action was applied
    done: bool  # episode over (success, failure or time limit)
    success: bool  # the task's success predicate holds after this step
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class ManipulationEnv(Protocol):
    """An environment a SkillMemo policy runs against; see the module docstring."""

    obs_dim: int
    action_dim: int
    control_hz: float
    max_steps: int  # the environment ends an episode (done=True) after at most this many steps

    @property
    def task(self) -> str:
        """The current instruction, e.g. "put strawberry in bowl"."""

    @property
    def task_tokens(self) -> np.ndarray:
        """(K,) int64 tokens of the current instruction (see protocol/episodes.py)."""

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> np.ndarray:
        """Start an episode: deterministic by ``seed``; ``options`` picks what an int cannot (a layout object)."""

    def step(self, action: np.ndarray) -> StepResult: ...

    def close(self) -> None: ...


@runtime_checkable
class MultiTaskEnv(ManipulationEnv, Protocol):
    """A :class:`ManipulationEnv` that can switch instructions: ``set_task(name)`` before ``reset``."""

    def set_task(self, task: str) -> None: ...


def env_names(env: Any, kind: str) -> list[str] | None:
    """``env.obs_names`` / ``env.action_names`` as a list of strings (``kind`` "obs" or "action"),
    or ``None`` when the environment has none; a wrong length is a ``ValueError``."""
    if kind not in ("obs", "action"):
        raise ValueError(f"kind={kind!r} is not 'obs' or 'action'")
    names = getattr(env, f"{kind}_names", None)
    if names is None:
        return None
    names = [str(n) for n in names]
    dim = int(getattr(env, f"{kind}_dim"))
    if len(names) != dim:
        raise ValueError(f"{type(env).__name__}.{kind}_names has {len(names)} names, {kind}_dim={dim}")
    return names


def env_config(env: Any) -> dict:
    """The environment's settings for episode metadata: ``env.config.to_dict()`` or ``{}``."""
    cfg = getattr(env, "config", None)
    to_dict = getattr(cfg, "to_dict", None)
    return dict(to_dict()) if callable(to_dict) else {}


# --------------------------------------------------------------------------------------- policy
@runtime_checkable
class Policy(Protocol):
    """What runs in an environment.  Optional methods: ``telemetry() -> dict`` (after each act),
    ``end_episode(success) -> Any`` (after the last step), ``close()`` (when done with it).

    ``telemetry()`` may return any of (all optional; extra keys are kept in recordings):

    * ``"gates"``: (N,) float, the gate weights of the N experts used for this step's action;
    * ``"similarity"``: float, the mean retrieval similarity of the chunk's memory query;
    * ``"reliable"``: bool, whether the memory passed the reliability check;
    * ``"weights"``: (N,) float, the top-k renormalised combine weights;
    * ``"memory_used"``: bool, whether fused gates were applied (False on fallback);
    * ``"memory_status"``, ``"chunk"``: the chunk's memory outcome and index (SkillMemoPolicy).

    Recordings store telemetry as strict JSON (arrays as lists, NaN as null).
    """

    def reset(self, task: str, task_tokens: np.ndarray) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


def policy_telemetry(policy: Any) -> dict:
    """The policy's telemetry for the last step, or ``{}`` when it has none."""
    fn = getattr(policy, "telemetry", None)
    if fn is None:
        return {}
    tel = fn()
    return dict(tel) if tel else {}


# ------------------------------------------------------------------------------------ factories
def parse_factory_args(pairs: list[str] | None, what: str = "factory argument") -> dict[str, Any]:
    """``["ckpt=run/model.pt", "lam=0.5"]`` -> ``{"ckpt": "run/model.pt", "lam": 0.5}`` (JSON where it parses)."""
    out: dict[str, Any] = {}
    for item in pairs or []:
        if "=" not in item:
            raise ValueError(f"{what} {item!r} is not key=value")
        k, v = item.split("=", 1)
        if not k.strip():
            raise ValueError(f"{what} {item!r} has an empty key")
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def _entry_point(group: str, name: str):
    from importlib.metadata import entry_points

    for ep in entry_points(group=group):
        if ep.name == name:
            return ep
    return None


def load_factory(spec: str, *, what: str = "factory", group: str | None = None) -> Callable[..., Any]:
    """The callable named by ``"package.module:attr"`` (``attr`` may be dotted: ``Class.method``),
    or by the name of an entry point in ``group``; ``ValueError`` naming ``what`` and the spec otherwise."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"{what} {spec!r}: expected 'package.module:factory'")
    spec = spec.strip()
    if ":" not in spec:
        ep = _entry_point(group, spec) if group else None
        if ep is None:
            hint = f" or the name of an entry point in group {group!r}" if group else ""
            raise ValueError(f"{what} {spec!r}: use 'package.module:factory'{hint}")
        try:
            factory = ep.load()
        except (ImportError, AttributeError) as e:
            raise ValueError(f"{what} {spec!r}: entry point {ep.value!r} does not load: {e}") from e
        if not callable(factory):
            raise ValueError(f"{what} {spec!r}: entry point {ep.value!r} is not callable")
        return factory
    mod_name, attr = spec.split(":", 1)
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"{what} {spec!r}: cannot import module {mod_name!r}: {e}") from e
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            break
    if obj is None or not callable(obj):
        raise ValueError(f"{what} {spec!r}: module {mod_name!r} has no callable {attr!r}")
    return obj


@dataclass(frozen=True)
class FactorySpec:
    """A factory by name and its keyword arguments, picklable, rebuilt in each worker process.

    ``FactorySpec("pkg.mod:make_env", {"n": 3}).build()`` is ``make_env(n=3)``; positional
    arguments of ``build(*args)`` come first (a demonstrator factory receives the env).
    """

    spec: str
    kwargs: dict = field(default_factory=dict)
    group: str | None = None  # entry-point group consulted for a spec without ':'

    def load(self) -> Callable[..., Any]:
        return load_factory(self.spec, group=self.group)

    def build(self, *args: Any) -> Any:
        return self.load()(*args, **self.kwargs)
