"""skillmemo-memd: the SkillMemo memory daemon.

Serves every bank in one data directory over Zenoh.  By default it runs as a Zenoh router
listening on ``tcp/127.0.0.1:7447`` (loopback only), with its data under the user's data
directory.  Robots connect to it as Zenoh clients.

Examples::

    skillmemo-memd                                   # loopback, default data dir
    skillmemo-memd --data /tmp/mem --listen tcp/127.0.0.1:7448
    skillmemo-memd --config fleet/memd.json5         # TLS, auth and ACL from a Zenoh config

SIGINT and SIGTERM stop it cleanly: no new queries, queued ones answered, usage flushed.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass, field, fields
from pathlib import Path

import platformdirs

from skillmemo.protocol.session import DEFAULT_ENDPOINT, ZenohArgs, add_zenoh_args, zenoh_args_from

log = logging.getLogger("skillmemo.memd")


def default_data_dir() -> str:
    return str(Path(platformdirs.user_data_dir("skillmemo")) / "memd")


@dataclass
class MemdConfig:
    data: str = field(default_factory=default_data_dir, metadata={"help": "data directory (one memd owns it)"})
    workers: int = field(default=4, metadata={"help": "worker threads answering queries"})
    flush_interval_s: float = field(default=1.0, metadata={"help": "how often usage counters are written; a crash loses at most this much"})
    half_life_s: float = field(default=7 * 86400.0, metadata={"help": "half-life of an entry's recency in the pruning utility, seconds"})
    blas_threads: int = field(default=1, metadata={"help": "BLAS threads for search (1 keeps tail latency low under concurrent load)"})
    log_level: str = field(default="INFO", metadata={"help": "DEBUG, INFO, WARNING or ERROR"})
    zenoh: ZenohArgs = field(default_factory=lambda: ZenohArgs(mode="router", listen=[DEFAULT_ENDPOINT]),
                             metadata={"help": "Zenoh session settings"})

    def __post_init__(self):
        if not isinstance(self.workers, int) or not 1 <= self.workers <= 64:
            raise ValueError(f"workers={self.workers!r} must be an integer in [1, 64]")
        if not self.flush_interval_s > 0:
            raise ValueError(f"flush_interval_s={self.flush_interval_s!r} must be > 0")
        if not self.half_life_s > 0:
            raise ValueError(f"half_life_s={self.half_life_s!r} must be > 0")
        if not isinstance(self.blas_threads, int) or self.blas_threads < 1:
            raise ValueError(f"blas_threads={self.blas_threads!r} must be an integer >= 1")
        if self.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ValueError(f"log_level={self.log_level!r} must be DEBUG, INFO, WARNING or ERROR")
        if not self.data:
            raise ValueError("data must be a directory path")


def parse_args(argv=None) -> MemdConfig:
    p = argparse.ArgumentParser(prog="skillmemo-memd", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    helps = {f.name: f.metadata.get("help", "") for f in fields(MemdConfig)}
    p.add_argument("--data", default=None, help=f"{helps['data']} (default {default_data_dir()})")
    p.add_argument("--workers", type=int, default=4, help=helps["workers"])
    p.add_argument("--flush-interval", dest="flush_interval_s", type=float, default=1.0, help=helps["flush_interval_s"])
    p.add_argument("--half-life", dest="half_life_s", type=float, default=7 * 86400.0, help=helps["half_life_s"])
    p.add_argument("--blas-threads", type=int, default=1, help=helps["blas_threads"])
    p.add_argument("--log-level", default="INFO", help=helps["log_level"])
    add_zenoh_args(p, default_mode="router", default_listen=[DEFAULT_ENDPOINT])
    ns = p.parse_args(argv)
    try:
        return MemdConfig(
            data=ns.data or default_data_dir(), workers=ns.workers, flush_interval_s=ns.flush_interval_s,
            half_life_s=ns.half_life_s, blas_threads=ns.blas_threads, log_level=ns.log_level,
            zenoh=zenoh_args_from(ns),
        )
    except ValueError as exc:
        p.error(str(exc))


def run(cfg: MemdConfig, stop: threading.Event | None = None) -> int:
    from threadpoolctl import threadpool_limits

    from .local import LocalMemory
    from .service import MemoryService, bank_summary
    from .store import DataDirLocked, StoreCorrupt

    stop = stop or threading.Event()
    threadpool_limits(cfg.blas_threads)
    try:
        memory = LocalMemory(cfg.data, half_life_s=cfg.half_life_s, flush_interval_s=cfg.flush_interval_s)
    except (DataDirLocked, StoreCorrupt, ValueError) as exc:  # ValueError: a bad SKILLMEMO_MAX_DB_PAGES
        log.error("%s", exc)
        return 2
    try:
        session = cfg.zenoh.open()
    except Exception as exc:  # zenoh.ZError and config errors: report and leave the data dir intact
        log.error("cannot open the Zenoh session (%s): %s", cfg.zenoh, exc)
        memory.close()
        return 2
    service = MemoryService(memory, session, workers=cfg.workers)
    service.start()
    banks = memory.stats()["banks"]
    log.info(
        "skillmemo-memd %s ready: data=%s mode=%s listen=%s connect=%s banks=%d pid=%d",
        service.server_id, cfg.data, cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect, len(banks), os.getpid(),
    )
    for st in banks.values():
        log.info("%s", bank_summary(st))
    while not stop.wait(0.5):
        pass
    log.info("stopping: finishing queued queries and flushing usage")
    service.stop()
    memory.close()
    session.close()
    log.info("stopped cleanly")
    return 0


def main(argv=None) -> int:
    cfg = parse_args(argv)
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return run(cfg, stop)


if __name__ == "__main__":
    sys.exit(main())
