"""The Zenoh flags shared by ``skillmemo-memd``, ``skillmemo-mem`` and robot clients.

``--mode``, ``--connect``, ``--listen`` and ``--config`` mean what they mean in zenoh's own
tools.  ``--config`` is a Zenoh JSON5 file passed through untouched, so TLS, user/password
authentication and access control come from Zenoh itself; the other flags are applied on top
of it.  Multicast scouting is off unless the config file turns it on: endpoints are explicit.

``--low-latency`` switches on zenoh's low-latency unicast transport (``transport/unicast/lowlatency``,
which needs ``transport/unicast/qos/enabled`` off).  It takes effect on a link only when both
ends ask for it (otherwise the two negotiate the ordinary transport), so memd and its robots
set it together.  It does not fragment: a message bigger than one batch is not delivered and
breaks the link (measured with zenoh 1.10 and the default 64 KB batch: a request or reply above
about 49,150 bytes got no answer, and no further query on that session got one either).  So a
low-latency session carries at most :func:`message_limit` bytes per message
(``limits.LOW_LATENCY_MAX_PAYLOAD_BYTES`` by default): :class:`~skillmemo.client.client.MemoryClient`
refuses a larger request before sending it (``payload_too_large``, naming the size and the
limit), and memd sizes its replies under it (shorter ``entries`` pages; ``payload_too_large``
for a reply that cannot shrink, such as a retrieval of too many queries at once).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from skillmemo.protocol import limits
from skillmemo.protocol.errors import MemoryUnavailable

MODES = ("peer", "router", "client")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class ZenohArgs:
    mode: str | None = field(default="peer", metadata={"help": "zenoh mode: peer, router or client; None keeps the config file's"})
    connect: list[str] = field(default_factory=list, metadata={"help": "endpoints to connect to, e.g. tcp/127.0.0.1:7447"})
    listen: list[str] = field(default_factory=list, metadata={"help": "endpoints to listen on, e.g. tcp/127.0.0.1:7447"})
    config: str | None = field(default=None, metadata={"help": "Zenoh JSON5 config file (TLS, auth, access control)"})
    retry_max_ms: int = field(default=1000, metadata={"help": "longest wait between reconnection attempts, ms"})
    low_latency: bool = field(default=False, metadata={
        "help": "zenoh's low-latency transport (QoS off; no fragmentation, so messages are limited to "
                "message_limit() bytes); effective only when both ends set it"})
    runtime: str = field(default="zenoh", metadata={
        "help": "Zenoh's async runtimes in this process: 'zenoh' (its own: 2 rx threads, 1 each for tx, app, "
                "acceptor and net) or 'compact' (all on one worker thread: fewer thread hand-offs per message, "
                "BENCHMARKS.md); it takes effect at the process's first session, and ZENOH_RUNTIME set in the "
                "environment wins over it"})

    def __post_init__(self):
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} must be one of {MODES}")
        if isinstance(self.connect, str):
            self.connect = [self.connect]
        if isinstance(self.listen, str):
            self.listen = [self.listen]
        for name in ("connect", "listen"):
            for ep in getattr(self, name):
                if "/" not in ep:
                    raise ValueError(f"{name} endpoint {ep!r} must look like tcp/HOST:PORT")
        if self.config is not None:
            if not Path(self.config).is_file():
                raise ValueError(f"config={self.config!r} is not a file")
            try:
                zenoh.Config.from_file(self.config)  # malformed or wrong-typed: said now, in one line
            except zenoh.ZError as exc:
                raise ValueError(f"config={self.config!r} is not a valid Zenoh config: {zenoh_error_text(exc)}") from None
        if self.retry_max_ms < 10:
            raise ValueError(f"retry_max_ms={self.retry_max_ms} must be >= 10")
        if not isinstance(self.low_latency, bool):
            raise ValueError(f"low_latency={self.low_latency!r} must be True or False")
        if self.runtime not in RUNTIMES:
            raise ValueError(f"runtime={self.runtime!r} must be one of {sorted(RUNTIMES)}")

    def to_config(self) -> zenoh.Config:
        """Build the zenoh.Config: the file (if any), then these flags on top."""
        conf = zenoh.Config.from_file(self.config) if self.config else zenoh.Config()
        if self.mode is not None:
            conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        if not self.config:
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("scouting/delay", "0")  # nothing to scout for: endpoints are explicit
        # Never fail to open because the server is not up yet: keep retrying in the background,
        # so a robot started before memd (or across a memd restart) connects on its own.
        conf.insert_json5("connect/exit_on_failure", "false")
        # (connect/timeout_ms keeps its mode default)
        conf.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": self.retry_max_ms, "period_increase_factor": 2}),
        )
        if self.low_latency:
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")  # zenoh refuses lowlatency with QoS on
        return conf

    def max_message_bytes(self) -> int:
        """The largest message (request or reply payload) a session opened from these settings
        may carry: :func:`message_limit` of :meth:`to_config`."""
        return message_limit(self.to_config())

    def open(self) -> zenoh.Session:
        use_runtime(self.runtime)
        return zenoh.open(self.to_config())

    def open_now(self) -> zenoh.Session:
        """:meth:`open`, for a command that is useless without its server (skillmemo-mem): a
        client-mode session whose endpoints refuse the connection fails at once with
        :class:`MemoryUnavailable` (one line, naming the endpoints), instead of retrying in
        the background until the command's timeout."""
        try:
            return self.open()
        except zenoh.ZError as exc:
            raise MemoryUnavailable(f"cannot connect to {', '.join(self.connect) or 'the config file endpoints'}: "
                                    f"{zenoh_error_text(exc)}") from None


# Zenoh's tokio runtimes (zenoh-runtime's ZENOH_RUNTIME, RON): every one handed over to a single
# one-thread "app" runtime.  On 2 cores it cut a retrieval's round trip by about 12% and memd's CPU
# per retrieval by about 10%, and raised 8 clients' throughput by about 20% (BENCHMARKS.md).
RUNTIMES = {
    "zenoh": None,
    "compact": "(rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app), "
               "app: (worker_threads: 1))",
}


def use_runtime(name: str) -> None:
    """Choose Zenoh's runtimes for this process (:data:`RUNTIMES`): sets ``ZENOH_RUNTIME`` unless
    it is set already.  Zenoh reads it when it starts its runtimes, at the process's first
    session, so a later call changes nothing."""
    spec = RUNTIMES[name]
    if spec is not None:
        os.environ.setdefault("ZENOH_RUNTIME", spec)


_RUST_AT = re.compile(r"\s+at\s+\S+\.rs:\d+\.?\s*$")
_SERDE = re.compile(r'msg: "(?P<msg>(?:[^"\\]|\\.)*)", location: Some\(Location \{ line: (?P<line>\d+), column: (?P<col>\d+) \}\)')
_PEST = re.compile(r"-->\s*(?P<line>\d+):(?P<col>\d+).*?=\s*(?P<msg>[^\n]+)", re.S)


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error as one readable line: without the Rust source location, a config parse
    error as its message and position.

    >>> zenoh_error_text(zenoh.ZError('JSON error: Message { msg: "unknown field `mood`", '
    ...     'location: Some(Location { line: 1, column: 2 }) } at /src/zenoh-config/src/lib.rs:1484.'))
    'unknown field `mood` (line 1, column 2)'
    """
    text = _RUST_AT.sub("", str(exc).strip())
    for pat in (_SERDE, _PEST):
        m = pat.search(text)
        if m:
            msg = m.group("msg").replace('\\"', '"').strip()
            return f"{_RUST_AT.sub('', msg)} (line {m.group('line')}, column {m.group('col')})"
    text = text.replace("Unable to connect to any of", "unable to connect to any of")
    text = re.sub(r"Single\(([^)]*)\)", r"\1", text)
    return " ".join(text.split())


def message_limit(conf: zenoh.Config) -> int:
    """Largest payload of one message on a session opened with ``conf``, in bytes.

    ``limits.MAX_PAYLOAD_BYTES`` on the ordinary transport (it fragments); with
    ``transport/unicast/lowlatency`` on (from ``--low-latency`` or a config file), which does not
    fragment, ``limits.LOW_LATENCY_MAX_PAYLOAD_BYTES``, lowered further when the config file's
    ``transport/link/tx/batch_size`` leaves less than that after ``LOW_LATENCY_HEADROOM_BYTES``
    of key expression and headers.

    >>> message_limit(ZenohArgs(low_latency=True).to_config()) == limits.LOW_LATENCY_MAX_PAYLOAD_BYTES
    True
    """
    if json.loads(conf.get_json("transport/unicast/lowlatency")) is not True:
        return limits.MAX_PAYLOAD_BYTES
    batch = int(json.loads(conf.get_json("transport/link/tx/batch_size")))
    return max(0, min(limits.LOW_LATENCY_MAX_PAYLOAD_BYTES, batch - limits.LOW_LATENCY_HEADROOM_BYTES))


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: str, default_connect=(), default_listen=()) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=MODES, default=None,
                   help=f"zenoh mode (default {default_mode}, or the config file's)")
    g.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to; repeatable (default {list(default_connect) or 'none'})")
    g.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on; repeatable (default {list(default_listen) or 'none'})")
    g.add_argument("--config", "-c", default=None, metavar="FILE",
                   help="Zenoh JSON5 config file, passed through (TLS, auth, access control)")
    g.add_argument("--low-latency", action="store_true", default=False,
                   help="zenoh's low-latency transport (QoS off); memd and its robots must all set it. It does not "
                        f"fragment, so a message is limited to {limits.LOW_LATENCY_MAX_PAYLOAD_BYTES} bytes: larger "
                        "requests are refused before sending, and bulk work (import, export) goes in smaller pages")
    g.add_argument("--zenoh-runtime", choices=sorted(RUNTIMES), default="zenoh",
                   help="Zenoh's async runtimes: zenoh (its own) or compact (one thread: about 12%% shorter round "
                        "trips and 20%% more retrievals/s on 2 cores, BENCHMARKS.md); ZENOH_RUNTIME in the "
                        "environment wins")
    parser.set_defaults(_zenoh_defaults=(default_mode, list(default_connect), list(default_listen)))


def zenoh_args_from(ns: argparse.Namespace) -> ZenohArgs:
    dm, dc, dl = ns._zenoh_defaults
    # A config file is not overridden by our defaults, only by explicit flags.  A Zenoh client
    # (memd behind a fleet's router: --mode client --connect ROUTER) gets no default listen
    # endpoint: it would bind the router's usual port beside the router, and a second such memd
    # on the machine would fail to start.
    mode = ns.mode if ns.mode is not None else (None if ns.config else dm)
    connect = ns.connect if ns.connect is not None else ([] if ns.config else dc)
    listen = ns.listen if ns.listen is not None else ([] if ns.config or mode == "client" else dl)
    return ZenohArgs(mode=mode, connect=connect, listen=listen, config=ns.config,
                     low_latency=bool(getattr(ns, "low_latency", False)), runtime=getattr(ns, "zenoh_runtime", "zenoh"))
