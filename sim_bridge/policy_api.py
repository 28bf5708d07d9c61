"""How policies, environments and demonstrators plug into sim_bridge (evaluation, collection, viewing).

The contracts themselves (``Policy``, ``ManipulationEnv``, ``StepResult``, the ``module:factory``
loader) live in :mod:`skillmemo.protocol.contracts`; this module names sim_bridge's defaults and
builds the three kinds of plug-in::

    policy        skillmemo-sim eval --policy SPEC [--policy-arg k=v ...]
                  factory(**policy_args) -> Policy            default "expert" (ScriptedExpert)
    environment   skillmemo-sim collect|eval --env-factory SPEC [--env-arg k=v ...]
                  factory(**env_args) -> ManipulationEnv       default "tabletop" (TabletopEnv)
    demonstrator  skillmemo-sim collect --demonstrator SPEC [--demonstrator-arg k=v ...]
                  factory(env, **demonstrator_args) -> Policy  default "expert" (scripted_expert)

A SPEC is ``package.module:factory`` (the attribute may be dotted, ``module:Class.method``), a
built-in name ("expert", "tabletop"), or the name of an entry point a package registers in the
group ``skillmemo.policies``, ``skillmemo.envs`` or ``skillmemo.demonstrators``::

    [project.entry-points."skillmemo.envs"]
    pointmass = "my_pkg.envs:make_pointmass"

Factory arguments from the command line are ``key=value`` pairs, values parsed as JSON where
possible (``lam=0.5`` is a float, ``ckpt=run/a.pt`` a string).  The policy is closed by
``skillmemo-sim eval`` at the end when it has ``close()``.

Tasks: for the tabletop, tasks, splits and seed ranges are those of :mod:`.tasks`.  For another
environment, a task is any name its ``set_task(name)`` accepts (``--tasks a,b``), or, when it has
no ``set_task``, only its own ``env.task``; splits do not apply.  Seed ranges are the same for
every environment: collection uses the train range, evaluation the test (or val) range.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Callable

from skillmemo.protocol.contracts import (
    FactorySpec,
    ManipulationEnv,
    Policy,
    load_factory,
    parse_factory_args,
    policy_telemetry,
)

__all__ = [
    "Policy", "policy_telemetry", "parse_policy_args", "load_policy", "load_env", "load_demonstrator",
    "EnvSpec", "DEFAULT_ENV", "DEFAULT_DEMONSTRATOR", "ENV_GROUP", "POLICY_GROUP", "DEMONSTRATOR_GROUP",
]

POLICY_GROUP = "skillmemo.policies"
ENV_GROUP = "skillmemo.envs"
DEMONSTRATOR_GROUP = "skillmemo.demonstrators"
DEFAULT_ENV = "skillmemo.sim_bridge.env:TabletopEnv"
DEFAULT_DEMONSTRATOR = "skillmemo.sim_bridge.expert:scripted_expert"
_ENV_ALIASES = {"tabletop": DEFAULT_ENV}
_DEMO_ALIASES = {"expert": DEFAULT_DEMONSTRATOR}


def parse_policy_args(pairs: list[str] | None) -> dict[str, Any]:
    """``["ckpt=run/model.pt", "lam=0.5"]`` -> ``{"ckpt": "run/model.pt", "lam": 0.5}``."""
    return parse_factory_args(pairs, what="policy argument")


def load_policy(spec: str, **kwargs: Any) -> Policy:
    """``"expert"`` (the scripted expert) or ``"package.module:factory"`` called with ``kwargs``."""
    if spec == "expert":
        from .expert import ScriptedExpert

        return ScriptedExpert(**kwargs)
    if ":" not in spec and not _has_entry_point(POLICY_GROUP, spec):
        raise ValueError(f"policy {spec!r}: use 'expert' or 'package.module:factory'")
    policy = load_factory(spec, what="policy", group=POLICY_GROUP)(**kwargs)
    if not isinstance(policy, Policy):
        raise TypeError(f"policy {spec!r}: factory returned {type(policy).__name__}, which lacks reset(task, task_tokens) / act(obs)")
    return policy


def _has_entry_point(group: str, name: str) -> bool:
    from importlib.metadata import entry_points

    return any(ep.name == name for ep in entry_points(group=group))


def _check_env(env: Any, spec: str) -> ManipulationEnv:
    if not isinstance(env, ManipulationEnv):
        need = "obs_dim, action_dim, control_hz, max_steps, task, task_tokens, reset(), step(), close()"
        raise TypeError(f"environment {spec!r}: factory returned {type(env).__name__}, which lacks some of {need}")
    return env


def load_env(spec: str | None = None, **kwargs: Any) -> ManipulationEnv:
    """An environment from a spec (default the tabletop) called with ``kwargs``."""
    spec = _ENV_ALIASES.get(spec or "tabletop", spec)
    return _check_env(load_factory(spec, what="environment", group=ENV_GROUP)(**kwargs), spec)


def load_demonstrator(spec: str | None, env: Any, **kwargs: Any) -> Policy:
    """A demonstrator for ``env`` from a spec (default the scripted expert): ``factory(env, **kwargs)``."""
    spec = _DEMO_ALIASES.get(spec or "expert", spec)
    demo = load_factory(spec, what="demonstrator", group=DEMONSTRATOR_GROUP)(env, **kwargs)
    if not isinstance(demo, Policy):
        raise TypeError(f"demonstrator {spec!r}: factory returned {type(demo).__name__}, which lacks reset(task, task_tokens) / act(obs)")
    return demo


def factory_name(factory: "str | FactorySpec | Callable[..., Any] | None", default: str) -> str:
    """A printable name of a factory given as a spec, a :class:`FactorySpec` or a callable."""
    if factory is None:
        return default
    if isinstance(factory, str):
        return factory
    if isinstance(factory, FactorySpec):
        return factory.spec
    return f"{getattr(factory, '__module__', '?')}:{getattr(factory, '__qualname__', type(factory).__name__)}"


def task_file_stem(name: str) -> str:
    """A file-name-safe form of a task name: ``"reach 2"`` -> ``"reach_2"``."""
    stem = re.sub(r"[^A-Za-z0-9_.=-]+", "_", str(name)).strip("._")
    if not stem:
        raise ValueError(f"task name {name!r} gives an empty file name")
    return stem


@dataclass(frozen=True)
class EnvSpec:
    """How collection and evaluation build their environments (picklable when ``factory`` is).

    ``factory=None`` is the tabletop: ``TabletopEnv(task=..., **overrides, **kwargs)`` (both are
    TabletopConfig fields) with the tabletop's tasks, splits and seed ranges.  Otherwise
    ``factory`` is a spec string, a :class:`FactorySpec` or a callable, called as
    ``factory(**kwargs)``; tasks are names for ``env.set_task`` and ``overrides`` must be empty.
    """

    factory: "str | FactorySpec | Callable[..., Any] | None" = None
    kwargs: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.factory, str) and _ENV_ALIASES.get(self.factory) == DEFAULT_ENV:
            object.__setattr__(self, "factory", None)  # "tabletop" is the default, with its tasks and splits
        if self.factory is not None and self.overrides:
            raise ValueError(f"env_overrides={self.overrides!r} are TabletopConfig overrides; "
                             f"environment {self.name!r} takes its settings as env_args")
        if self.factory is None:
            both = sorted(set(self.kwargs) & set(self.overrides))
            if both:
                raise ValueError(f"tabletop setting(s) {both} given both as env_overrides and as env_args")

    @property
    def is_tabletop(self) -> bool:
        return self.factory is None

    @property
    def name(self) -> str:
        return factory_name(self.factory, "tabletop")

    @property
    def settings(self) -> dict:
        """What the environment was configured with: the tabletop's overrides, or the factory's arguments."""
        return {**self.overrides, **self.kwargs}

    def build(self, task: Any = None) -> ManipulationEnv:
        """A new environment, switched to ``task`` when given."""
        if self.factory is None:
            from .env import TabletopEnv

            return TabletopEnv(**({"task": task.short if hasattr(task, "short") else task} if task is not None else {}),
                               **self.settings)
        if isinstance(self.factory, str):
            env = load_env(self.factory, **self.kwargs)
        elif isinstance(self.factory, FactorySpec):
            make = load_factory(self.factory.spec, what="environment", group=self.factory.group or ENV_GROUP)
            env = _check_env(make(**{**self.factory.kwargs, **self.kwargs}), self.name)
        else:
            env = _check_env(self.factory(**self.kwargs), self.name)
        if task is not None:
            select_task(env, task)
        return env


def select_task(env: Any, task: Any) -> None:
    """``env.set_task(task)``; an environment without ``set_task`` only runs its own ``env.task``."""
    fn = getattr(env, "set_task", None)
    if callable(fn):
        fn(task)
    elif str(task) != env.task:
        raise ValueError(f"environment {type(env).__name__} has no set_task(): it runs only its task {env.task!r}, not {task!r}")
