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

A factory that fails (it raises, or returns something that is not a policy or an environment)
raises :class:`FactoryFailed`, a ``ValueError`` that names the factory and its error in one line,
in this process or in a worker of ``eval`` or ``collect`` (``skillmemo-sim`` then ends with it
and exit status 2).  Errors that already say what went wrong in their own terms pass through as
they are: ``ValueError`` (a bad argument value), ``OSError`` (a missing checkpoint) and the
memory's errors (``MemoryRejected``, ``MemoryUnavailable``).  Before workers start,
:func:`check_call` binds the arguments against the factory's signature, so a missing or
unexpected argument is said once, by the parent.

Tasks: for the tabletop, tasks, splits and seed ranges are those of :mod:`.tasks`.  For another
environment, a task is any name its ``set_task(name)`` accepts (``--tasks a,b``), or, when it has
no ``set_task``, only its own ``env.task``; splits do not apply.  Seed ranges are the same for
every environment: collection uses the train range, evaluation the test (or val) range.
"""

from __future__ import annotations

import inspect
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
from skillmemo.protocol.errors import SkillMemoError

__all__ = [
    "Policy", "policy_telemetry", "parse_policy_args", "load_policy", "load_env", "load_demonstrator",
    "EnvSpec", "FactoryFailed", "check_call", "DEFAULT_ENV", "DEFAULT_DEMONSTRATOR", "ENV_GROUP", "POLICY_GROUP", "DEMONSTRATOR_GROUP",
]

POLICY_GROUP = "skillmemo.policies"
ENV_GROUP = "skillmemo.envs"
DEMONSTRATOR_GROUP = "skillmemo.demonstrators"
DEFAULT_ENV = "skillmemo.sim_bridge.env:TabletopEnv"
DEFAULT_DEMONSTRATOR = "skillmemo.sim_bridge.expert:scripted_expert"
_ENV_ALIASES = {"tabletop": DEFAULT_ENV}
_DEMO_ALIASES = {"expert": DEFAULT_DEMONSTRATOR}


class FactoryFailed(ValueError):
    """A plug-in factory (``what``: policy, environment or demonstrator; ``spec``: its name) failed
    with ``error`` (``"TypeError: ..."``), or returned the wrong kind of object.  A ValueError, so
    every command line reports it in one line with exit status 2; it pickles, so it reaches the
    parent of a worker process."""

    def __init__(self, what: str, spec: str, error: str):
        super().__init__(what, spec, error)
        self.what, self.spec, self.error = what, spec, error

    def __str__(self) -> str:
        return f"{self.what} {self.spec!r} failed: {self.error}"


# errors a factory raises that already say what is wrong, in their own terms (see the module docstring)
_PASS_THROUGH = (ValueError, OSError, SkillMemoError)


def call_factory(what: str, spec: str, make: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``make(*args, **kwargs)``; any error but those of ``_PASS_THROUGH`` as :class:`FactoryFailed`."""
    try:
        return make(*args, **kwargs)
    except _PASS_THROUGH:
        raise
    except Exception as exc:  # a plug-in's own code: any error it has is reported as data, in one line
        raise FactoryFailed(what, spec, f"{type(exc).__name__}: {exc}") from exc


def check_call(what: str, spec: str, make: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
    """Raise :class:`FactoryFailed` now if ``make(*args, **kwargs)`` could not bind its arguments
    (a missing or an unexpected one), without calling it: what a parent checks before it starts
    workers that would each build the factory.  A callable without a readable signature passes."""
    try:
        sig = inspect.signature(make)
    except (TypeError, ValueError):
        return
    try:
        sig.bind(*args, **kwargs)
    except TypeError as exc:
        raise FactoryFailed(what, spec, f"TypeError: {exc} (its arguments: {sig})") from None


def policy_factory(spec: str) -> Callable[..., Any]:
    """The callable ``load_policy(spec, ...)`` calls."""
    if spec == "expert":
        from .expert import ScriptedExpert

        return ScriptedExpert
    if ":" not in spec and not _has_entry_point(POLICY_GROUP, spec):
        raise ValueError(f"policy {spec!r}: use 'expert' or 'package.module:factory'")
    return load_factory(spec, what="policy", group=POLICY_GROUP)


def parse_policy_args(pairs: list[str] | None) -> dict[str, Any]:
    """``["ckpt=run/model.pt", "lam=0.5"]`` -> ``{"ckpt": "run/model.pt", "lam": 0.5}``."""
    return parse_factory_args(pairs, what="policy argument")


def load_policy(spec: str, **kwargs: Any) -> Policy:
    """``"expert"`` (the scripted expert) or ``"package.module:factory"`` called with ``kwargs``."""
    policy = call_factory("policy", spec, policy_factory(spec), **kwargs)
    if not isinstance(policy, Policy):
        raise FactoryFailed("policy", spec, f"it returned {type(policy).__name__}, which lacks reset(task, task_tokens) / act(obs)")
    return policy


def _has_entry_point(group: str, name: str) -> bool:
    from importlib.metadata import entry_points

    return any(ep.name == name for ep in entry_points(group=group))


def _check_env(env: Any, spec: str) -> ManipulationEnv:
    if not isinstance(env, ManipulationEnv):
        need = "obs_dim, action_dim, control_hz, max_steps, task, task_tokens, reset(), step(), close()"
        raise FactoryFailed("environment", spec, f"it returned {type(env).__name__}, which lacks some of {need}")
    return env


def load_env(spec: str | None = None, **kwargs: Any) -> ManipulationEnv:
    """An environment from a spec (default the tabletop) called with ``kwargs``."""
    spec = _ENV_ALIASES.get(spec or "tabletop", spec)
    return _check_env(call_factory("environment", spec, load_factory(spec, what="environment", group=ENV_GROUP), **kwargs), spec)


def demonstrator_factory(spec: "str | FactorySpec | Callable[..., Any] | None") -> tuple[str, Callable[..., Any], dict]:
    """(name, the callable, its preset keyword arguments) of a demonstrator given as a spec
    (``None``: the scripted expert), a :class:`FactorySpec` or a callable."""
    if isinstance(spec, FactorySpec):
        return spec.spec, load_factory(spec.spec, what="demonstrator", group=spec.group or DEMONSTRATOR_GROUP), dict(spec.kwargs)
    if spec is None or isinstance(spec, str):
        name = _DEMO_ALIASES.get(spec or "expert", spec)
        return name, load_factory(name, what="demonstrator", group=DEMONSTRATOR_GROUP), {}
    return factory_name(spec, "expert"), spec, {}


def load_demonstrator(spec: "str | FactorySpec | Callable[..., Any] | None", env: Any, **kwargs: Any) -> Policy:
    """A demonstrator for ``env`` (default the scripted expert): ``factory(env, **kwargs)``."""
    name, make, preset = demonstrator_factory(spec)
    demo = call_factory("demonstrator", name, make, env, **{**preset, **kwargs})
    if not isinstance(demo, Policy):
        raise FactoryFailed("demonstrator", name, f"it returned {type(demo).__name__}, which lacks reset(task, task_tokens) / act(obs)")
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

    def make(self) -> tuple[Callable[..., Any], dict]:
        """(the environment's factory, the keyword arguments it is called with, but ``task``)."""
        if self.factory is None:
            from .env import TabletopEnv

            return TabletopEnv, self.settings
        if isinstance(self.factory, str):
            spec = _ENV_ALIASES.get(self.factory, self.factory)
            return load_factory(spec, what="environment", group=ENV_GROUP), dict(self.kwargs)
        if isinstance(self.factory, FactorySpec):
            make = load_factory(self.factory.spec, what="environment", group=self.factory.group or ENV_GROUP)
            return make, {**self.factory.kwargs, **self.kwargs}
        return self.factory, dict(self.kwargs)

    def check(self) -> None:
        """Raise :class:`FactoryFailed` now if the factory cannot take its arguments (before workers start)."""
        make, kwargs = self.make()
        check_call("environment", self.name, make, **kwargs)

    def build(self, task: Any = None) -> ManipulationEnv:
        """A new environment, switched to ``task`` when given."""
        make, kwargs = self.make()
        if self.factory is None:
            kw = {"task": task.short if hasattr(task, "short") else task} if task is not None else {}
            return call_factory("environment", self.name, make, **kw, **kwargs)
        env = _check_env(call_factory("environment", self.name, make, **kwargs), self.name)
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
