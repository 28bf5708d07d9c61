"""One config style for every part: validated dataclasses whose CLI flags derive from them.

Torch-free and numpy-free, so memd, the sim and the policy all use it.

* :func:`opt` makes a dataclass field with a default, a help text and its bounds
  (``min``, ``max``, ``gt``, ``choices``, ``nullable``, ``min_len``; for tuples the bounds apply
  to each item).  The kind (bool, int, float, str, name, tuple, dict) comes from the default,
  or from ``kind=`` / ``of=`` when the default cannot say (``None``, an empty tuple).
* :class:`Config` is the base: ``__post_init__`` calls :func:`validate`, whose errors name
  ``Class.field=value``; ``to_dict`` / ``from_dict`` round-trip through JSON.
* :func:`add_config_flags` derives one flag per field (``--n-experts 5``, ``--no-progress``,
  ``--task-vocab 6,4``, ``--delta none``); :func:`config_from_args` builds the config back,
  from the flags actually given.
* :func:`describe` prints the help of a config class.
* :func:`is_int` / :func:`is_number` are the one scalar check of the project (a bool is neither).
* :class:`ArgumentParser` is argparse for every console script: a misspelt option is named as
  an unknown option with the nearest real one (``unknown option --conect; did you mean
  --connect?``), not as the error argparse meets next (an invalid sub-command choice).

Example::

    import argparse
    from dataclasses import dataclass
    from skillmemo.protocol.config import Config, add_config_flags, config_from_args, opt

    @dataclass
    class Demo(Config):
        rate: float = opt(10.0, "control rate (Hz)", min=1.0, max=60.0)
        names: tuple = opt(("a",), "names to run", of="name", min_len=1)
        delta: float = opt(None, "threshold (None = the bank's)", kind="float", min=-1.0, max=1.0)

    ap = argparse.ArgumentParser()
    add_config_flags(ap, Demo)
    cfg = config_from_args(Demo, ap.parse_args(["--rate", "20", "--names", "a,b"]))
    assert cfg == Demo(rate=20.0, names=("a", "b"))
    try:
        Demo(rate=100)
    except ValueError as e:
        assert str(e) == "Demo.rate=100 must be <= 60.0"
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import numbers
import sys
from dataclasses import MISSING, asdict, field, fields
from typing import Any, Callable

from .keys import NAME_PATTERN, is_name

KINDS = ("bool", "int", "float", "str", "name", "tuple", "dict", "object")
ITEM_KINDS = ("int", "float", "str", "name")
_NONE_WORDS = ("none", "null")


# ---------------------------------------------------------------------------- scalar checks
def is_int(v: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def is_number(v: Any, finite: bool = True) -> bool:
    """A real number (int, float or numpy scalar), not a bool; finite unless ``finite=False``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    return not finite or math.isfinite(v)


# ---------------------------------------------------------------------------- fields
def opt(
    default: Any = MISSING,
    help: str = "",
    *,
    factory: Callable[[], Any] | None = None,
    kind: str | None = None,
    of: str | None = None,
    min: float | None = None,
    max: float | None = None,
    gt: float | None = None,
    choices: tuple | None = None,
    nullable: bool = False,
    min_len: int | None = None,
    flag: str | None = None,
    cli: bool = True,
) -> Any:
    """A dataclass field with a default (or ``factory``), a help text and its bounds.

    ``kind`` / ``of`` (the item kind of a tuple) are needed only when the default does not
    show them.  A ``None`` default makes the field nullable.  ``flag`` renames the CLI flag
    (default ``--field-name``); ``cli=False`` keeps the field off the command line.
    """
    if (default is MISSING) == (factory is None):
        raise TypeError("opt() needs exactly one of a default and a factory")
    sample = factory() if factory is not None else default
    if kind is None:
        kind = _kind_of(sample)
        if kind is None:
            raise TypeError(f"opt({default!r}, {help!r}) needs kind=, the default does not show it")
    if kind not in KINDS:
        raise TypeError(f"opt kind={kind!r} must be one of {KINDS}")
    if kind == "tuple":
        if of is None and sample:
            of = _kind_of(sample[0])
        if of not in ITEM_KINDS:
            raise TypeError(f"opt({default!r}, {help!r}) needs of= one of {ITEM_KINDS} for its items")
    meta = {"help": help, "kind": kind, "nullable": nullable or sample is None, "cli": cli}
    for k, v in (("of", of), ("min", min), ("max", max), ("gt", gt), ("choices", choices), ("min_len", min_len), ("flag", flag)):
        if v is not None:
            meta[k] = tuple(v) if k == "choices" else v
    if kind == "object":
        meta["type"] = type(sample)
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def _kind_of(v: Any) -> str | None:
    if v is None:
        return None
    for t, k in ((bool, "bool"), (int, "int"), (float, "float"), (str, "str"), (tuple, "tuple"), (dict, "dict")):
        if isinstance(v, t):
            return k
    return "object"


def field_default(f) -> Any:
    """The default of a dataclass field (calling its factory)."""
    return f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]


# ---------------------------------------------------------------------------- validation
def config_error(obj: Any, name: str, why: str) -> ValueError:
    """``ValueError("<Class>.<name>=<value> <why>")`` for a field of a config instance."""
    return ValueError(f"{type(obj).__name__}.{name}={getattr(obj, name)!r} {why}")


def _check_item(v: Any, kind: str, m: dict) -> tuple[Any, str | None]:
    """(normalised value, None) or (v, what is wrong) for one scalar of ``kind``."""
    if kind == "bool":
        if not isinstance(v, bool):
            return v, "must be a bool"
    elif kind == "int":
        if not is_int(v):
            return v, "must be an integer"
        v = int(v)
    elif kind == "float":
        if not is_number(v):
            return v, "must be a finite number"
        if not isinstance(v, (int, float)):
            v = float(v)
    elif kind == "str":
        if not isinstance(v, str):
            return v, "must be a string"
    elif kind == "name":
        if not is_name(v):
            return v, f"must match {NAME_PATTERN}"
    if "choices" in m and v not in m["choices"]:
        return v, f"must be one of {list(m['choices'])}"
    if kind in ("int", "float"):
        if "min" in m and v < m["min"]:
            return v, f"must be >= {m['min']}"
        if "max" in m and v > m["max"]:
            return v, f"must be <= {m['max']}"
        if "gt" in m and not v > m["gt"]:
            return v, f"must be > {m['gt']}"
    return v, None


def validate(obj: Any) -> None:
    """Check every :func:`opt` field of a config dataclass against its kind and bounds.

    Raises ``ValueError("<Class>.<field>=<value> must ...")``.  Normalises in place: a list
    for a tuple field becomes a tuple, a numpy scalar a Python one.
    """
    for f in fields(obj):
        m = f.metadata
        kind = m.get("kind")
        if kind is None:  # a plain dataclass field, not made by opt()
            continue
        v = getattr(obj, f.name)
        if v is None:
            if m["nullable"]:
                continue
            raise config_error(obj, f.name, "must not be None")
        if kind == "tuple":
            if isinstance(v, list):
                v = tuple(v)
            if not isinstance(v, tuple):
                raise config_error(obj, f.name, f"must be a tuple of {m['of']} items")
            items = []
            for i, x in enumerate(v):
                x, why = _check_item(x, m["of"], m)
                if why:
                    raise config_error(obj, f.name, f"has {x!r} at [{i}], which {why}")
                items.append(x)
            v = tuple(items)
        elif kind == "dict":
            if not isinstance(v, dict):
                raise config_error(obj, f.name, "must be a dict")
        elif kind == "object":
            if not isinstance(v, m["type"]):
                raise config_error(obj, f.name, f"must be a {m['type'].__name__}")
        else:
            v, why = _check_item(v, kind, m)
            if why:
                raise config_error(obj, f.name, why)
        if "min_len" in m and len(v) < m["min_len"]:
            raise config_error(obj, f.name, f"must have at least {m['min_len']} item(s)")
        if v is not getattr(obj, f.name):
            object.__setattr__(obj, f.name, v)  # works for frozen dataclasses too


def describe(cls: type) -> str:
    """One line per field: name, default and help."""
    lines = [cls.__name__]
    for f in fields(cls):
        lines.append(f"  {f.name} = {field_default(f)!r}: {f.metadata.get('help', '')}")
    return "\n".join(lines)


class Config:
    """Base of the config dataclasses: validation on construction, dict round trip."""

    def __post_init__(self):
        validate(self)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        names = {f.name for f in fields(cls)}
        extra = set(d) - names
        if extra:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(extra)}")
        return cls(**d)  # lists read back from JSON become tuples in validate()


# ---------------------------------------------------------------------------- command line
def os_error_text(exc: OSError) -> str:
    """An OSError as a command line prints it: ``PATH: what`` (``str(exc)`` when it names no path).

    >>> os_error_text(NotADirectoryError(20, "Not a directory", "afile/sub"))
    'afile/sub: Not a directory'
    """
    if exc.filename is None or exc.strerror is None:
        return str(exc)
    return f"{exc.filename}: {exc.strerror}"


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors are one line and name an unknown option first.

    argparse sets an option it does not know aside and goes on, so ``--conect EP stats`` fails
    on ``EP`` as an invalid command.  Here any usage error of a command line holding an option
    that no parser of the command (sub-commands included) knows says so, with the nearest known
    option (difflib).  Sub-parsers made with ``add_subparsers`` are of this class too.

    >>> ap = ArgumentParser(prog="demo")
    >>> _ = ap.add_argument("--connect")
    >>> ap.unknown_option_message(["--conect", "x"])
    'unknown option --conect; did you mean --connect?'
    """

    def parse_known_args(self, args=None, namespace=None):
        self._argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def _known_options(self) -> set[str]:
        known = set(self._option_string_actions)
        for action in self._actions:
            choices = action.choices if isinstance(action.choices, dict) else {}  # a sub-command action: name -> parser
            for sub in choices.values():
                if isinstance(sub, ArgumentParser):
                    known |= sub._known_options()
        return known

    def unknown_option_message(self, argv: list[str]) -> str | None:
        """``unknown option X; did you mean Y?`` for the first option in ``argv`` no parser knows."""
        known = self._known_options()
        for tok in argv:
            if tok == "--":
                break
            if not tok.startswith("--") or len(tok) < 3:
                continue
            name = tok.split("=", 1)[0]
            if name in known or (self.allow_abbrev and any(k.startswith(name) for k in known)):
                continue
            near = difflib.get_close_matches(name, sorted(k for k in known if k.startswith("--")), n=1, cutoff=0.6)
            return f"unknown option {name}" + (f"; did you mean {near[0]}?" if near else f" (see {self.prog} --help)")
        return None

    def error(self, message: str):
        """One line on stderr, ``PROG: error: WHAT (see PROG --help)``, and exit status 2 (the
        usage of a command with many flags would bury the line that matters)."""
        unknown = self.unknown_option_message(getattr(self, "_argv", None) or [])
        self.exit(2, f"{self.prog}: error: {unknown or message} (see {self.prog} --help)\n")


def _parser_of(kind: str, nullable: bool) -> Callable[[str], Any]:
    base: Callable[[str], Any] = {"int": int, "float": float}.get(kind, str)
    if not nullable:
        return base

    def parse(s: str):
        return None if s.strip().lower() in _NONE_WORDS else base(s)

    parse.__name__ = base.__name__  # argparse names the type in "invalid float value"
    return parse


def _tuple_parser(of: str, nullable: bool) -> Callable[[str], Any]:
    item = _parser_of(of, False)

    def parse(s: str):
        if nullable and s.strip().lower() in _NONE_WORDS:
            return None
        return tuple(item(x.strip()) for x in s.split(",") if x.strip())

    parse.__name__ = f"comma list of {item.__name__}"
    return parse


def _dict_parser(s: str) -> dict:
    v = json.loads(s)
    if not isinstance(v, dict):
        raise ValueError(f"{s!r} is not a JSON object")
    return v


_dict_parser.__name__ = "JSON object"


def flag_name(f) -> str:
    """The CLI flag of a config field: ``opt(flag=...)`` or ``--field-name``."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def add_config_flags(ap: argparse.ArgumentParser, cls: type, title: str | None = None, skip: tuple[str, ...] = (),
                     default_text: dict[str, str] | None = None):
    """One flag per :func:`opt` field of ``cls`` (except ``cli=False`` ones and ``skip``).

    ``default_text`` replaces the shown default of some fields, e.g. ``{"obs_dim": "from the
    demos"}`` where the command fills the field from its input when the flag is not given.

    A flag not given leaves the dataclass default (it is absent from the namespace); the
    values are checked once, by the config itself, in :func:`config_from_args`.  Returns the
    argument group.
    """
    g = ap.add_argument_group(title or cls.__name__)
    for f in fields(cls):
        m = f.metadata
        if "kind" not in m or not m["cli"] or f.name in skip:
            continue
        kind, nullable = m["kind"], m["nullable"]
        shown = f" (one of {', '.join(map(str, m['choices']))})" if "choices" in m else ""
        dflt = (default_text or {}).get(f.name, repr(field_default(f)))
        helptext = f"{m.get('help', '')}{shown} (default {dflt})".replace("%", "%%")
        kw: dict[str, Any] = dict(dest=f.name, default=argparse.SUPPRESS, help=helptext)
        if kind == "bool":
            g.add_argument(flag_name(f), action=argparse.BooleanOptionalAction, **kw)
        elif kind == "tuple":
            g.add_argument(flag_name(f), type=_tuple_parser(m["of"], nullable), metavar="A,B", **kw)
        elif kind == "dict":
            g.add_argument(flag_name(f), type=_dict_parser, metavar="JSON", **kw)
        elif kind == "object":
            raise TypeError(f"{cls.__name__}.{f.name}: a {m['type'].__name__} field has no flag; give it cli=False")
        else:
            metavar = flag_name(f).lstrip("-").replace("-", "_").upper()
            g.add_argument(flag_name(f), type=_parser_of(kind, nullable), metavar=metavar, **kw)
    return g


def config_from_args(cls: type, args: argparse.Namespace, **defaults: Any):
    """Build ``cls`` from the flags :func:`add_config_flags` added and were given.

    ``defaults`` fill fields whose flag was not given (e.g. sizes taken from the data);
    a flag given on the command line wins.  Raises ``ValueError`` naming the bad field.
    """
    kw = {f.name: getattr(args, f.name) for f in fields(cls)
          if f.metadata.get("kind") and f.metadata["cli"] and hasattr(args, f.name)}
    for k, v in defaults.items():
        kw.setdefault(k, v)
    return cls(**kw)
