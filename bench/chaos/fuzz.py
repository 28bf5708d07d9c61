"""Wire fuzzer for skillmemo-memd, built on hypothesis.

Hostile messages go to a real memd on its real key expressions: for every op (insert, retrieve,
feedback, prune, delete, stats, entries, entry, and the admin create/banks/stats) a request
map whose fields take hostile values (wrong types, NaN/Inf, huge and negative numbers, arrays of
every allowed dtype and odd shapes, unknown fields, bad ``request_id``/``deadline_ms``/
``sent_at``), mixed with valid requests, plus raw bytes, maps of another schema version and
non-map msgpack.  Every answer is checked:

* an error reply decodes to ``{code, message}`` with a known code other than ``internal``;
* an ok reply decodes, and has the op's shape (``ids`` for insert, ``results`` for retrieve...);
* every request is answered (no hang) and memd is alive at the end;
* the fuzz bank changes only by accepted requests: its ``inserts``, ``entries``,
  ``retrievals`` and ``feedback`` counters equal what the accepted replies imply.

Run the long variant (>= 100,000 messages) and write RELIABILITY.md's fuzz section::

    .venv/bin/python bench/chaos/fuzz.py                # 100,000 messages
    .venv/bin/python bench/chaos/fuzz.py --messages 5000 --no-report

``tests/chaos/test_fuzz.py`` runs a short variant (marked ``slow``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import hypothesis
import msgpack
import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from _report import finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
BANK = "fz"
D, N, L = 8, 2, 3
REPORT_BEGIN = "<!-- fuzz:begin -->"
REPORT_END = "<!-- fuzz:end -->"
OPS = ("insert", "retrieve", "feedback", "prune", "delete", "stats", "entries", "entry")
ADMIN_OPS = ("create", "banks", "stats")
FIELDS = {
    "insert": ("keys", "values", "prov", "feature_space", "request_id"),
    "retrieve": ("q", "top_n", "feature_space", "delta"),
    "feedback": ("ids", "success"),
    "prune": ("criteria", "dry_run"),
    "delete": ("ids",),
    "stats": (),
    "entries": ("offset", "limit", "with_arrays"),
    "entry": ("id",),
    "create": ("schema", "exist_ok"),
    "banks": (),
}
DTYPES = ("<f4", "<f8", "<i8", "<i4", "<u8", "|u1", "|b1", "<f2")


# ---------------------------------------------------------------------------- strategies
def _arrays():
    @st.composite
    def arr(draw):
        dt = draw(st.sampled_from(DTYPES))
        shape = draw(st.lists(st.integers(0, 9), min_size=0, max_size=4))
        n = int(np.prod(shape)) if shape else 1
        if n > 2000:
            shape, n = [n % 50], n % 50
        raw = draw(st.binary(min_size=n * np.dtype(dt).itemsize, max_size=n * np.dtype(dt).itemsize))
        return np.frombuffer(raw, dt).reshape(shape)
    return arr()


_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=80), st.binary(max_size=80),
    st.sampled_from([0, 1, -1, 2**31, 10**9, 0.0, -0.0, 1e308, "fs", BANK, "", " ", "fz\n"]),
)
_hostile = st.recursive(st.one_of(_scalars, _arrays()),
                        lambda kids: st.one_of(st.lists(kids, max_size=5), st.dictionaries(st.text(max_size=12), kids, max_size=5)),
                        max_leaves=12)


@st.composite
def valid_request(draw, op: str) -> dict:
    """A request memd should accept (mostly), to exercise the paths that change the bank."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if op == "insert":
        b = draw(st.integers(1, 4))
        msg = {"keys": rng.normal(size=(b, D)).astype(np.float32), "values": rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32),
               "prov": {"robot_id": draw(st.sampled_from(["r1", "r2"])), "task": "t", "episode": "e"}, "feature_space": "fs"}
        if draw(st.booleans()):
            msg["request_id"] = draw(st.sampled_from(["same-1", "same-2"]) | st.uuids().map(lambda u: u.hex))
        return msg
    if op == "retrieve":
        return {"q": rng.normal(size=(draw(st.integers(1, 3)), D)).astype(np.float32), "top_n": draw(st.integers(1, 5)),
                "feature_space": "fs", "delta": draw(st.none() | st.floats(-1, 1))}
    if op == "feedback":
        return {"ids": draw(st.lists(st.integers(0, 200), max_size=4)), "success": draw(st.booleans())}
    if op == "delete":
        return {"ids": draw(st.lists(st.integers(0, 400), max_size=2))}
    if op == "prune":
        return {"criteria": {"min_failure_ratio": 1.0, "min_lookups": 1000}, "dry_run": draw(st.booleans())}
    if op == "entries":
        return {"offset": draw(st.integers(0, 50)), "limit": draw(st.integers(0, 20)), "with_arrays": draw(st.booleans())}
    if op == "entry":
        return {"id": draw(st.integers(0, 100))}
    if op == "create":
        return {"schema": {"name": draw(st.sampled_from([BANK, "fz2", "fz3"])), "key_dim": draw(st.integers(1, 16)),
                           "n_experts": 2, "segment_len": 3, "feature_space": "fs", "capacity": draw(st.integers(1, 50))},
                "exist_ok": draw(st.booleans())}
    return {}


@st.composite
def hostile_request(draw, op: str) -> dict:
    msg = draw(valid_request(op)) if draw(st.booleans()) else {}
    for f in FIELDS.get(op, ()) + ("deadline_ms", "sent_at", "request_id", "junk"):
        if draw(st.integers(0, 3)) == 0:
            msg[f] = draw(_hostile)
    for f in list(msg):
        if draw(st.integers(0, 9)) == 0:
            del msg[f]
    return msg


@st.composite
def message(draw):
    """(key expression, payload bytes, the map it encodes or None, kind)."""
    admin = draw(st.integers(0, 5)) == 0
    op = draw(st.sampled_from(ADMIN_OPS if admin else OPS + ("nope",)))
    bank = "_admin" if admin else draw(st.sampled_from([BANK, BANK, BANK, "nope", "fz2"]) | st.from_regex(r"[A-Za-z0-9_.-]{1,70}", fullmatch=True))
    key = f"skillmemo/v1/{bank}/{op}"
    kind = draw(st.sampled_from(["valid", "valid", "hostile", "hostile", "hostile", "raw", "version", "nonmap"]))
    if kind == "raw":
        return key, draw(st.binary(max_size=300)), None, kind
    if kind == "nonmap":
        small = st.integers(-(2**63), 2**64 - 1)
        return key, msgpack.packb(draw(st.one_of(small, st.text(max_size=20), st.lists(small, max_size=4)))), None, kind
    msg = draw(valid_request(op)) if kind == "valid" else draw(hostile_request(op))
    if kind == "version":
        msg = {**msg, "v": draw(st.sampled_from([0, 2, "1", None, 1.0]))}
    return key, msg, msg, kind


# ---------------------------------------------------------------------------- harness
@dataclass
class FuzzResult:
    messages: int = 0
    sent: int = 0  # (some generated maps msgpack cannot carry, some key expressions Zenoh refuses)
    ok: int = 0
    errors: dict = field(default_factory=dict)  # structured error replies by code
    internal: int = 0  # error replies with code "internal" (a bug)
    unstructured: int = 0  # replies that are neither a decodable result nor a structured error
    wrong_shape: int = 0  # ok replies without the op's fields
    hangs: int = 0  # no reply at all within the timeout
    model_mismatches: int = 0  # bank counters that differ from what the accepted replies imply
    alive: bool = True
    rss_mb: float = 0.0
    hwm_mb: float = 0.0
    seconds: float = 0.0
    failures: list = field(default_factory=list)  # the first few, for the report

    def ok_overall(self) -> bool:
        return (self.internal == 0 and self.unstructured == 0 and self.wrong_shape == 0 and self.hangs == 0
                and self.model_mismatches == 0 and self.alive and self.sent > 0)


class Fuzzer:
    """Sends messages to one memd and keeps the model of the fuzz bank."""

    def __init__(self, memd, timeout: float = 5.0):
        from skillmemo.protocol.schema import BankSchema

        self.memd = memd
        self.client = memd.client(timeout=10)
        self.client.create_bank(BankSchema(BANK, D, N, L, "fs", capacity=1_000_000, delta=0.0))
        self.timeout = timeout
        self.res = FuzzResult()
        self.model = {"inserts": 0, "entries": 0, "retrievals": 0, "feedback": 0}
        self.request_ids: dict[str, list[int]] = {}

    def fail(self, what: str, key: str, msg, detail: str) -> None:
        if len(self.res.failures) < 10:
            self.res.failures.append({"what": what, "key": key, "msg": repr(msg)[:300], "detail": detail[:300]})

    def send(self, key: str, payload, msg, kind: str) -> None:
        import zenoh

        from skillmemo.protocol import codec
        from skillmemo.protocol.errors import ErrorCode

        self.res.messages += 1
        if isinstance(payload, dict):
            try:
                payload = codec.encode_raw(payload) if "v" in payload else codec.encode(payload)
            except (TypeError, ValueError, OverflowError):
                return  # not encodable: nothing to send
        try:
            replies = list(self.client.session.get(key, payload=payload, timeout=self.timeout))
        except zenoh.ZError:
            return  # a key expression Zenoh itself refuses
        self.res.sent += 1
        if not replies or (len(replies) == 1 and replies[0].err is not None
                           and replies[0].err.payload.to_bytes().strip() == b"Timeout"):
            self.res.hangs += 1
            self.fail("hang", key, msg, "no reply")
            return
        bank, op = key.split("/")[2], key.split("/")[3]
        for r in replies:
            if r.err is not None:
                raw = r.err.payload.to_bytes()
                try:
                    body = codec.decode(raw)
                    code = ErrorCode(body["code"])
                    assert isinstance(body["message"], str) and body["message"]
                except Exception as exc:  # anything else is an unstructured reply
                    self.res.unstructured += 1
                    self.fail("unstructured error", key, msg, f"{exc}: {raw[:100]!r}")
                    continue
                self.res.errors[code.value] = self.res.errors.get(code.value, 0) + 1
                if code is ErrorCode.INTERNAL:
                    self.res.internal += 1
                    self.fail("internal", key, msg, body["message"])
                continue
            raw = r.ok.payload.to_bytes()
            try:
                body = json.loads(raw) if op == "stats" else codec.decode(raw)
            except Exception as exc:  # anything else is an unstructured reply
                self.res.unstructured += 1
                self.fail("unstructured ok", key, msg, str(exc))
                continue
            self.res.ok += 1
            self.account(bank, op, msg, body, key)

    def account(self, bank: str, op: str, msg, body: dict, key: str) -> None:
        want = {"insert": "ids", "retrieve": "results", "feedback": "found", "delete": "deleted", "prune": "ids",
                "entries": "entries", "entry": "entry", "create": "schema", "banks": "banks"}.get(op)
        if want is not None and want not in body:
            self.res.wrong_shape += 1
            self.fail("wrong shape", key, msg, str(list(body)))
            return
        if bank != BANK:
            return
        if op == "insert":
            ids = [int(i) for i in np.asarray(body["ids"]).tolist()]
            rid = msg.get("request_id") if isinstance(msg, dict) else None
            if isinstance(rid, str) and rid in self.request_ids:
                if self.request_ids[rid] != ids:
                    self.res.model_mismatches += 1
                    self.fail("replay ids", key, msg, f"{ids} != {self.request_ids[rid]}")
                return
            if isinstance(rid, str):
                self.request_ids[rid] = ids
            self.model["inserts"] += len(ids)
            self.model["entries"] += len(ids)
        elif op == "retrieve":
            self.model["retrievals"] += len(body["results"])
        elif op == "feedback":
            self.model["feedback"] += 1
        elif op == "delete":
            self.model["entries"] -= int(body["deleted"])
        elif op == "prune" and not body.get("dry_run"):
            self.model["entries"] -= len(body["ids"])

    def check_model(self) -> None:
        st_ = self.client.stats(BANK)
        got = {k: st_[k] for k in self.model}
        if got != self.model:
            self.res.model_mismatches += 1
            self.fail("model", BANK, None, f"bank {got} != accepted replies {self.model}")
            self.model = dict(got)  # count each divergence once

    def finish(self) -> FuzzResult:
        self.check_model()
        pid = self.memd.proc.pid
        self.res.alive = self.memd.proc.poll() is None
        if self.res.alive:
            status = dict(ln.split(":", 1) for ln in open(f"/proc/{pid}/status") if ":" in ln)
            self.res.rss_mb = int(status["VmRSS"].split()[0]) / 1024
            self.res.hwm_mb = int(status["VmHWM"].split()[0]) / 1024
        return self.res


def run_fuzz(workdir: str | Path, messages: int = 100_000, seed: int = 0, check_every: int = 500,
             timeout: float = 5.0) -> FuzzResult:
    """Send ``messages`` generated messages to a fresh memd; returns the tally."""
    from skillmemo.memory_server.process import MemdProcess

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with MemdProcess(work / "data", log_path=work / "memd.log").start(wait=60) as memd:
        fz = Fuzzer(memd, timeout=timeout)  # a message unanswered within it is a hang

        @settings(max_examples=messages, deadline=None, database=None, derandomize=False, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(message())
        def one(m):
            fz.send(*m)
            if fz.res.messages % check_every == 0:
                fz.check_model()

        hypothesis.seed(seed)(one)()
        res = fz.finish()
    res.seconds = round(time.monotonic() - t0, 1)
    return res


def report_section(r: FuzzResult, command: str) -> str:
    errs = ", ".join(f"{k} {v}" for k, v in sorted(r.errors.items(), key=lambda kv: -kv[1]))
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}`:",
        "",
        "| wire fuzzer | value |",
        "|---|---|",
        f"| messages generated / sent / wall time | {r.messages} / {r.sent} / {r.seconds} s |",
        f"| answered ok / with a structured error | {r.ok} / {sum(r.errors.values())} ({errs}) |",
        f"| crashes / hangs / unstructured replies / internal errors | **{0 if r.alive else 1} / {r.hangs} / {r.unstructured} / {r.internal}** |",
        f"| ok replies without the op's fields | {r.wrong_shape} |",
        f"| bank counters not matching the accepted replies | **{r.model_mismatches}** |",
        f"| memd RSS at the end / peak | {r.rss_mb:.0f} MB / {r.hwm_mb:.0f} MB (bound: 300 MB) |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


RSS_BOUND_MB = 300.0  # the documented bound on memd's peak RSS under the fuzzer


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--messages", type=int, default=100_000, help="hostile messages to send (default 100,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None, help="keep data and logs here (default: a temp dir)")
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"), help="file whose fuzz section is rewritten")
    p.add_argument("--no-report", action="store_true", help="print the results only")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-fuzz-") as tmp:
        res = run_fuzz(Path(args.workdir or tmp), args.messages, args.seed)
    return finish(res, report_section, "fuzz.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END,
                  res.ok_overall() and res.hwm_mb <= RSS_BOUND_MB)


if __name__ == "__main__":
    sys.exit(main())
