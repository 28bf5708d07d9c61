"""skillmemo-mem: inspect and administer a running skillmemo-memd.

Examples (memd on the default endpoint, tcp/127.0.0.1:7447)::

    skillmemo-mem stats                       # a table of every bank
    skillmemo-mem stats --json                # the same as JSON
    skillmemo-mem create skills --dim 256 --experts 5 --segment-len 16 --feature-space enc-1a2b
    skillmemo-mem banks
    skillmemo-mem ls skills --limit 20
    skillmemo-mem show skills 42
    skillmemo-mem prune skills --unused-for 3d --failure-ratio 0.8 --dry-run
    skillmemo-mem delete skills 42 43
    skillmemo-mem export skills skills.mcap
    skillmemo-mem import skills.mcap --as skills-copy
    skillmemo-mem --shards a,b,c stats        # a bank sharded over memd shards a, b, c: totals, then each shard

Exit status: 0 on success, 1 when the server refused the request, 2 on bad usage or a bad
value (a flag, a file that is not a bank export), 3 when no server answered (a refused
connection fails at once), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from skillmemo.protocol import defaults
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.config import ArgumentParser, os_error_text
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.schema import MAX_TIMESTAMP, BankSchema, PruneCriteria
from skillmemo.client.session import DEFAULT_ENDPOINT, add_zenoh_args, zenoh_args_from

_DUR = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhdw]?)\s*$")
_UNIT = {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def duration(text: str) -> float:
    """'90', '90s', '15m', '12h', '3d', '2w' -> seconds."""
    m = _DUR.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration like 90s, 15m, 12h, 3d or 2w")
    return float(m.group(1)) * _UNIT[m.group(2)]


def _fmt(v, nd=3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def stats_table(stats: dict) -> str:
    """The readable table ``skillmemo-mem stats`` prints."""
    cols = ["bank", "entries", "inserts", "retrievals", "reliable", "mean_sim", "prunes a/u/f/k", "robots", "p50_us", "p99_us"]
    rows = []
    for name, s in stats["banks"].items():
        p = s["prunes"]
        lat = s["latency_us"]
        rows.append([
            name,
            f"{s['entries']}/{s['capacity']}",
            str(s["inserts"]),
            str(s["retrievals"]),
            _fmt(s["reliable_fraction"]),
            _fmt(s["mean_similarity"]),
            f"{p['age']}/{p['unused']}/{p['failure']}/{p['keep']}",
            ",".join(f"{r or '?'}:{c}" for r, c in s["robots"].items()) or "-",
            _fmt(lat["p50"], 0),
            _fmt(lat["p99"], 0),
        ])
    if not rows:
        return "no banks"
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    line = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(cols), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _ts(t: float) -> str:
    """A stored timestamp as local time; 0 is "never", and anything that is not a calendar
    date (out of range, NaN, written before the wire bounds) prints as the number it is."""
    if t == 0:
        return "never"
    try:
        if not 0 < t <= MAX_TIMESTAMP:
            raise ValueError("out of range")
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))
    except (OverflowError, OSError, ValueError, TypeError):
        return f"{t!r}"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="skillmemo-mem", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_zenoh_args(p, default_mode="client", default_connect=[DEFAULT_ENDPOINT])
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each reply (default 5)")
    p.add_argument("--shards", default=None, metavar="A,B,C",
                   help="the banks are sharded over memd shards with these names (skillmemo-memd --shard): "
                        "talk to all of them (default: one unsharded memd)")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("stats", help="per-bank statistics")
    s.add_argument("bank", nargs="?", help="one bank (default: all)")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(fn=cmd_stats)

    sub.add_parser("banks", help="list banks and their schemas").set_defaults(fn=cmd_banks)

    c = sub.add_parser("create", help="create a bank")
    c.add_argument("name")
    c.add_argument("--dim", type=int, required=True, help="key dimension d")
    c.add_argument("--experts", type=int, required=True, help="number of experts N")
    c.add_argument("--segment-len", type=int, required=True, help="segment length L")
    c.add_argument("--feature-space", required=True, help="fingerprint of the encoder producing the keys")
    c.add_argument("--capacity", type=int, default=defaults.CAPACITY, help=f"M_max (default {defaults.CAPACITY})")
    c.add_argument("--delta", type=float, default=defaults.DELTA, help=f"reliability threshold (default {defaults.DELTA})")
    c.add_argument("--exist-ok", action="store_true", help="succeed if an identical bank exists")
    c.set_defaults(fn=cmd_create)

    ls = sub.add_parser("ls", help="list entries of a bank")
    ls.add_argument("bank")
    ls.add_argument("--offset", type=int, default=0)
    ls.add_argument("--limit", type=int, default=50)
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(fn=cmd_ls)

    sh = sub.add_parser("show", help="one entry with its key and gating profile")
    sh.add_argument("bank")
    sh.add_argument("id", type=int)
    sh.add_argument("--json", action="store_true")
    sh.set_defaults(fn=cmd_show)

    pr = sub.add_parser("prune", help="prune entries by criteria (any criterion matching removes)")
    pr.add_argument("bank")
    pr.add_argument("--older-than", type=duration, help="created longer ago than this (e.g. 30d)")
    pr.add_argument("--unused-for", type=duration, help="not reliably retrieved for this long (e.g. 7d)")
    pr.add_argument("--failure-ratio", type=float, help="failures/(uses+failures) at least this")
    pr.add_argument("--min-lookups", type=int, default=1, help="lookups needed before --failure-ratio applies")
    pr.add_argument("--keep", type=int, help="then keep at most this many, lowest utility removed first")
    pr.add_argument("--dry-run", action="store_true", help="list what would be removed, remove nothing")
    pr.add_argument("--json", action="store_true")
    pr.set_defaults(fn=cmd_prune)

    d = sub.add_parser("delete", help="delete entries by id")
    d.add_argument("bank")
    d.add_argument("ids", type=int, nargs="+")
    d.set_defaults(fn=cmd_delete)

    ex = sub.add_parser("export", help="write a bank to an MCAP file")
    ex.add_argument("bank")
    ex.add_argument("file")
    ex.set_defaults(fn=cmd_export)

    im = sub.add_parser("import", help="create a bank from an MCAP export and insert its entries")
    im.add_argument("file")
    im.add_argument("--as", dest="rename", help="import under another bank name")
    im.set_defaults(fn=cmd_import)
    return p


def cmd_stats(args, mem, pr) -> None:
    st = mem.stats(args.bank)
    if args.bank:
        st = {"banks": {args.bank: st}}
    alive = mem.shards_alive(timeout=min(args.timeout, 1.0)) if hasattr(mem, "shards_alive") else None
    if alive is not None:
        st["alive"] = alive
    if args.json:
        pr(json.dumps(st, indent=2))
        return
    pr(stats_table(st))
    if alive is not None:
        pr("")
        pr(shards_table(st, alive))


def shards_table(stats: dict, alive: dict[str, list[str]]) -> str:
    """Per shard of a sharded memory: up (its liveliness token) or down, its memd ids, and its
    entries per bank (``-`` when it did not answer)."""
    names = sorted(stats["banks"])
    lines = []
    for shard, servers in alive.items():
        per = []
        for n in names:
            s = stats["banks"][n]["shards"].get(shard)
            per.append(f"{n}={s['entries'] if s is not None else '-'}")
        state = "up" if servers else "DOWN"
        lines.append(f"shard {shard}: {state:<4} memd={','.join(servers) or '-'}  " + (" ".join(per) or "no banks"))
    return "\n".join(lines)


NO_BANKS = "no banks (create one with skillmemo-mem create, or skillmemo-policy build-memory)"


def cmd_banks(args, mem, pr) -> None:
    banks = mem.list_banks()
    if not banks:
        pr(NO_BANKS)
    for s in banks:
        pr(f"{s.name}  d={s.key_dim} N={s.n_experts} L={s.segment_len} capacity={s.capacity} delta={s.delta} feature_space={s.feature_space}")


def cmd_create(args, mem, pr) -> None:
    schema = BankSchema(args.name, args.dim, args.experts, args.segment_len, args.feature_space, args.capacity, args.delta)
    try:
        s = mem.create_bank(schema, exist_ok=args.exist_ok)
    except MemoryRejected as exc:
        if exc.code is not ErrorCode.BANK_EXISTS:
            raise
        old = next((b for b in mem.list_banks() if b.name == args.name), None)
        if old == schema:  # the API's "pass exist_ok" is this flag here
            raise MemoryRejected(exc.code, f"bank {args.name!r} already exists with this schema: pass --exist-ok to reuse it") from None
        raise MemoryRejected(exc.code, f"bank {args.name!r} already exists with another schema "
                             f"({old.to_wire() if old else 'unknown'}): choose another name") from None
    pr(f"created {s.name}: {s.to_wire()}")


def cmd_ls(args, mem, pr) -> None:
    es = mem.entries(args.bank, args.offset, args.limit)
    if args.json:
        pr(json.dumps([{k: v for k, v in e.to_wire().items() if k not in ("key", "value")} for e in es], indent=2))
        return
    pr(f"{'id':>8}  {'robot':<12} {'task':<28} {'episode':<14} {'created':<19}  uses  fails  succ/fail  last_used")
    for e in es:
        p = e.provenance
        pr(f"{e.id:>8}  {p.robot_id[:12]:<12} {p.task[:28]:<28} {p.episode[:14]:<14} {_ts(p.created):<19}  "
           f"{e.uses:>4}  {e.failures:>5}  {e.successes:>4}/{e.outcome_failures:<4}  {_ts(e.last_used)}")


def cmd_show(args, mem, pr) -> None:
    e = mem.entry(args.bank, args.id)
    if args.json:
        w = e.to_wire()
        w["key"], w["value"] = e.key.tolist(), e.value.tolist()
        pr(json.dumps(w, indent=2))
        return
    p = e.provenance
    pr(f"entry {e.id} of {args.bank}: robot={p.robot_id!r} task={p.task!r} episode={p.episode!r} created={_ts(p.created)}")
    pr(f"usage: uses={e.uses} failures={e.failures} last_used={_ts(e.last_used)} outcomes={e.successes} ok / {e.outcome_failures} failed")
    pr(f"key (d={e.key.shape[0]}): norm={np.linalg.norm(e.key):.4f} first={np.array2string(e.key[:6], precision=3)}")
    pr(f"gating profile (L={e.value.shape[0]} x N={e.value.shape[1]}), dominant expert per step: {e.value.argmax(axis=1).tolist()}")
    with np.printoptions(precision=3, suppress=True):
        pr(e.value)


def cmd_prune(args, mem, pr) -> None:
    crit = PruneCriteria(args.older_than, args.unused_for, args.failure_ratio, args.min_lookups, args.keep)
    rep = mem.prune(args.bank, crit, dry_run=args.dry_run)
    if args.json:
        pr(json.dumps(vars(rep), indent=2))
        return
    verb = "would remove" if rep.dry_run else "removed"
    pr(f"{verb} {len(rep.ids)} entries")
    for i, r in zip(rep.ids, rep.reasons):
        pr(f"  {i}  {r}")


def cmd_delete(args, mem, pr) -> None:
    n = mem.delete(args.bank, args.ids)
    pr(f"deleted {n} of {len(args.ids)} ids")


class LazyBar:
    """A tqdm bar on stderr that appears with the first progress, so a command that fails before
    any (a bad file, an unknown bank) prints its one error line and nothing else."""

    def __init__(self, **kw):
        self.kw, self.bar = kw, None

    def update(self, n: int) -> None:
        if self.bar is None:
            self.bar = tqdm(file=sys.stderr, **self.kw)
        self.bar.update(n)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()


def cmd_export(args, mem, pr) -> None:
    from .bank_io import export_bank

    out = Path(args.file)
    if out.is_dir():
        raise ValueError(f"{out} is a directory: give the export a file name, e.g. {out / (args.bank + '.mcap')}")
    if not out.parent.is_dir():
        raise ValueError(f"{out.parent} is not a directory: create it first, or export elsewhere")

    with LazyBar(desc=f"export {args.bank}", unit="entry") as bar:
        n = export_bank(mem, args.bank, args.file, progress=bar.update)
    pr(f"exported {n} entries of {args.bank} to {args.file}")


def cmd_import(args, mem, pr) -> None:
    from .bank_io import import_bank

    with LazyBar(desc="import", unit="entry") as bar:
        schema, ids = import_bank(mem, args.file, rename=args.rename, progress=bar.update)
    pr(f"imported {len(ids)} entries into {schema.name}")


def run(args, mem: MemoryClient, out=None) -> int:
    """Run the parsed command ``args.fn`` against ``mem``, printing to ``out``."""
    out = out if out is not None else sys.stdout  # looked up per call: a default bound at import goes stale
    try:
        args.fn(args, mem, lambda *a: print(*a, file=out))
    except MemoryRejected as exc:
        if exc.code is ErrorCode.UNKNOWN_BANK:
            raise MemoryRejected(exc.code, f"{exc.message}; {_nearest_bank(mem, _bank_arg(args))}") from None
        raise
    return 0


def _bank_arg(args) -> str | None:
    return getattr(args, "bank", None) or getattr(args, "rename", None)


def _nearest_bank(mem, name: str | None) -> str:
    """What to say after an unknown bank name: the nearest existing name, if one is close."""
    try:
        names = [b.name for b in mem.list_banks(timeout=min(mem.timeout, 2.0))]
    except (MemoryRejected, MemoryUnavailable):
        names = []
    near = difflib.get_close_matches(name, names, n=1, cutoff=0.6) if name else []
    if near:
        return f"did you mean {near[0]!r}?"
    return "skillmemo-mem banks lists the banks" if names else "there are no banks yet (skillmemo-mem create makes one)"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        zargs = zenoh_args_from(args)
    except ValueError as exc:
        parser.error(str(exc))
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        parser.error(f"--timeout: timeout={args.timeout!r} must be a positive number of seconds")
    session = None
    try:
        if args.shards is not None:
            from skillmemo.client.sharded import ShardedMemory

            from skillmemo.client.sharded import check_shards

            try:
                shards = check_shards(args.shards)
            except ValueError as exc:
                parser.error(f"--shards: {exc}")
            zargs.open_now().close()  # a refused connection fails now, not after --timeout
            mem_cm = ShardedMemory(shards, zenoh_args=zargs, timeout=args.timeout)
        else:
            # a command is useless without its server: a refused connection fails now, not after --timeout
            session = zargs.open_now()
            mem_cm = MemoryClient(session=session, timeout=args.timeout, max_message_bytes=zargs.max_message_bytes())
        try:
            with mem_cm as mem:
                return run(args, mem)
        finally:
            if session is not None:
                session.close()
    except MemoryRejected as exc:
        print(f"skillmemo-mem: refused: {exc}", file=sys.stderr)
        return 1
    except MemoryUnavailable as exc:
        where = ", ".join(zargs.connect) or f"the endpoints of {zargs.config}"
        print(f"skillmemo-mem: {exc}; is skillmemo-memd running and reachable at {where}?", file=sys.stderr)
        return 3
    except ValueError as exc:  # a bad value: a file that is not a bank export, an export onto a directory ...
        print(f"skillmemo-mem: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the export's directory vanished, is not writable, the disk is full ...
        print(f"skillmemo-mem: error: {os_error_text(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        kept = {"export": f"nothing written (no {getattr(args, 'file', '')} and no .partial left)",
                "import": "the entries inserted so far stay in the bank: check with skillmemo-mem stats before importing "
                          "again, or import under a new name with --as"}.get(args.cmd, "a change already sent may have been made")
        print(f"\nskillmemo-mem {args.cmd}: interrupted; {kept}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
