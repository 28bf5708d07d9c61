"""skillmemo-memd: the SkillMemo memory daemon.

Serves every bank in one data directory over Zenoh.  By default it runs as a Zenoh router
listening on ``tcp/127.0.0.1:7447`` (loopback only), with its data under the user's data
directory.  Robots connect to it as Zenoh clients.

Examples::

    skillmemo-memd                                   # loopback, default data dir
    skillmemo-memd --data /tmp/mem --listen tcp/127.0.0.1:7448
    skillmemo-memd --config fleet/memd.json5         # TLS, auth and ACL from a Zenoh config
    skillmemo-memd --large-lane-mb 64                # hold at most 64 MB of large requests
    skillmemo-memd --shard b --data /srv/mem-b --mode peer --listen tcp/0.0.0.0:7448 --connect tcp/router:7447

With ``--shard NAME`` memd serves one shard of sharded banks: only the keys under
``skillmemo/v1/_shard/NAME/``, with entry ids in the shard's own id space; clients reach the
shards with ``ShardedMemory`` (``open_memory("zenoh-shards:tcp/router:7447#a,b,c")``).  A data
directory belongs to one shard for good: memd refuses to start on a store with ids of another.

SIGINT and SIGTERM stop it cleanly: no new queries, queued ones answered, usage flushed.
A stop that takes longer than ``--stop-timeout`` (a wedged Zenoh link, say) writes every
thread's stack to the log and exits at once, as a crash would: what was acknowledged is on
disk already; at most the usage counters of the last flush interval are lost.
SIGUSR1 writes every thread's stack to the log and changes nothing else (what is it doing?).

Exit status: 0 after a clean stop, 1 after a stop that overran ``--stop-timeout``, 2 on bad
usage or a bad value (a flag, the Zenoh config) or when another memd holds the data directory.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import platformdirs

from skillmemo.protocol import defaults, limits
from skillmemo.protocol.config import ArgumentParser, Config, add_config_flags, config_from_args, opt
from skillmemo.client.session import DEFAULT_ENDPOINT, ZenohArgs, add_zenoh_args, zenoh_args_from, zenoh_error_text

log = logging.getLogger("skillmemo.memd")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def default_data_dir() -> str:
    return str(Path(platformdirs.user_data_dir("skillmemo")) / "memd")


def _default_zenoh() -> ZenohArgs:
    return ZenohArgs(mode="router", listen=[DEFAULT_ENDPOINT])


@dataclass
class MemdConfig(Config):
    """Settings of one memd; every field but ``zenoh`` is a flag (``--flush-interval``, ...)."""

    data: str = opt(factory=default_data_dir, help="data directory (one memd owns it)", min_len=1)
    workers: int = opt(defaults.MEMD_WORKERS, "worker threads answering queries", min=1, max=64)
    flush_interval_s: float = opt(defaults.FLUSH_INTERVAL_S, "how often usage counters are written, seconds; a crash loses at most this much",
                                  gt=0.0, flag="--flush-interval")
    half_life_s: float = opt(defaults.HALF_LIFE_S, "half-life of an entry's recency in the pruning utility, seconds",
                             gt=0.0, flag="--half-life")
    serve: str = opt("hybrid", "how small retrievals are answered: hybrid (on Zenoh's thread when idle, batched by the workers "
                     "under a backlog), workers (always handed to the workers), inline (always on Zenoh's thread)",
                     choices=("hybrid", "workers", "inline"))
    blas_threads: int = opt(1, "BLAS threads for search (1 keeps tail latency low under concurrent load)", min=1)
    clock_tolerance_s: float = opt(defaults.CLOCK_TOLERANCE_S, "how far robots' clocks may disagree with memd's, seconds: a request older than its "
                                   "deadline by more than this when memd reads it is dropped as expired", min=0.0,
                                   flag="--clock-tolerance")
    request_id_window: int = opt(limits.REQUEST_ID_WINDOW, "insert request ids remembered per bank, so that inserts are exactly once "
                                 "(the retry of an older id is a new insert)", min=1, flag="--request-id-window")
    large_lane_mb: int = opt(limits.LARGE_LANE_BYTES >> 20, "MB of request payloads the large-request lane may hold, queued and in "
                             "service; a large request (over 1 MB, or a retrieval over the small lane's bounds) beyond it is "
                             "refused with 'busy' before it is decoded, so memd's RSS stays under the bound RELIABILITY.md gives "
                             "(one request is always admitted into an empty lane)", min=1, max=1 << 20, flag="--large-lane-mb")
    shard: str = opt(None, "serve one shard of sharded banks under this name (keys skillmemo/v1/_shard/NAME/**, "
                     "ids in its own id space); none: the one memd of its banks", kind="name")
    stop_timeout_s: float = opt(30.0, "seconds a stop may take (queued queries answered, usage flushed, Zenoh closed); past it "
                                "memd writes every thread's stack to its log and exits with status 1, as a crash would",
                                gt=0.0, flag="--stop-timeout")
    log_level: str = opt("INFO", "log level", choices=LOG_LEVELS)
    zenoh: ZenohArgs = opt(factory=_default_zenoh, help="Zenoh session settings (the zenoh flags)", cli=False)

    def __post_init__(self):
        if isinstance(self.log_level, str):
            self.log_level = self.log_level.upper()  # --log-level debug works too
        super().__post_init__()


def build_parser() -> argparse.ArgumentParser:
    """The flags of skillmemo-memd: one per MemdConfig field, then the zenoh flags."""
    p = ArgumentParser(prog="skillmemo-memd", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(p, MemdConfig, "memd")
    add_zenoh_args(p, default_mode="router", default_listen=[DEFAULT_ENDPOINT])
    return p


def parse_args(argv=None) -> MemdConfig:
    """Flags -> a validated MemdConfig; a bad value is a usage error (exit status 2)."""
    p = build_parser()
    ns = p.parse_args(argv)
    try:
        return config_from_args(MemdConfig, ns, zenoh=zenoh_args_from(ns))
    except ValueError as exc:
        p.error(str(exc))


def data_dir_error(data: str, exc: OSError) -> str:
    """One line on why ``data`` cannot be memd's data directory, and what to do."""
    where = exc.filename if exc.filename is not None else data
    if isinstance(exc, (FileExistsError, NotADirectoryError)):
        return f"--data {data}: {where} is not a directory; give --data a directory (it is created if missing)"
    if isinstance(exc, PermissionError):
        return f"--data {data}: permission denied on {where}; give --data a directory this user may write"
    return f"--data {data}: {exc.strerror or exc} ({where})"


def run(cfg: MemdConfig, stop: threading.Event | None = None) -> int:
    from threadpoolctl import threadpool_limits

    from skillmemo.client.sharded import id_space

    from .local import LocalMemory
    from .service import MemoryService, bank_summary
    from .store import DataDirLocked, StoreCorrupt

    stop = stop or threading.Event()
    threadpool_limits(cfg.blas_threads)
    try:
        memory = LocalMemory(cfg.data, half_life_s=cfg.half_life_s, flush_interval_s=cfg.flush_interval_s,
                             request_id_window=cfg.request_id_window,
                             id_space=None if cfg.shard is None else id_space(cfg.shard))
    except (DataDirLocked, StoreCorrupt, ValueError) as exc:  # ValueError: a bad SKILLMEMO_MAX_DB_PAGES, ids of another shard
        log.error("%s", exc)
        return 2
    except OSError as exc:  # --data is a file, under a file, or not writable by this user
        log.error("%s", data_dir_error(cfg.data, exc))
        return 2
    try:
        session = cfg.zenoh.open()
    except Exception as exc:  # zenoh.ZError and config errors: report and leave the data dir intact
        z = cfg.zenoh
        log.error("cannot open the Zenoh session (mode=%s listen=%s connect=%s config=%s): %s",
                  z.mode, ",".join(z.listen) or "-", ",".join(z.connect) or "-", z.config or "-", zenoh_error_text(exc))
        memory.close()
        return 2
    service = MemoryService(memory, session, workers=cfg.workers, clock_tolerance_s=cfg.clock_tolerance_s,
                            serve=cfg.serve, shard=cfg.shard, max_reply_bytes=cfg.zenoh.max_message_bytes(),
                            large_lane_bytes=cfg.large_lane_mb << 20)
    service.start()
    banks = memory.stats()["banks"]
    log.info(
        "skillmemo-memd %s ready: shard=%s data=%s mode=%s listen=%s connect=%s low_latency=%s banks=%d pid=%d",
        service.server_id, cfg.shard or "-", cfg.data, cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect, cfg.zenoh.low_latency,
        len(banks), os.getpid(),
    )
    for st in banks.values():
        log.info("%s", bank_summary(st))
    while not stop.wait(0.5):
        pass
    log.info("stopping: finishing queued queries and flushing usage")
    stop_within(cfg.stop_timeout_s, service.stop, memory.close, session.close)
    log.info("stopped cleanly")
    return 0


def stop_within(timeout_s: float, *steps) -> None:
    """Run ``steps`` in order; if they have not all returned after ``timeout_s`` seconds, write
    every thread's stack to stderr (memd's log) and end the process with status 1.

    faulthandler's watchdog is a C thread: it fires even when the step that hangs holds the GIL
    (as a call into Zenoh's Rust code may).  Ending the process is safe for the store, which
    survives SIGKILL: every acknowledged write is committed before its reply."""
    faulthandler.dump_traceback_later(timeout_s, exit=True, file=sys.stderr)
    try:
        for step in steps:
            step()
    finally:
        faulthandler.cancel_dump_traceback_later()


def main(argv=None) -> int:
    cfg = parse_args(argv)
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID`: every thread's stack to the log, memd serving on (a C handler: no GIL needed)
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    return run(cfg, stop)


if __name__ == "__main__":
    sys.exit(main())
