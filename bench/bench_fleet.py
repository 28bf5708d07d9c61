"""A fleet of robots on one memd, through one Zenoh router (issue 31, section 3).

    python bench/bench_fleet.py                                  # 32 robots, 600 s through a router, then 600 s without it
    python bench/bench_fleet.py --duration 60                    # a short run (what bench/run_all.py runs)
    python bench/bench_fleet.py --shards 1 2 3 --no-baseline     # the same fleet on 1, 2 and 3 memd shards: one table
    python bench/bench_fleet.py --robots 2 --duration 5 --episode-s 1 --no-baseline   # a functional check

What runs, all real processes on loopback, every Zenoh endpoint explicit and multicast scouting off:

* a Zenoh router (``--router``, the default): a zenoh-python session in mode ``router`` in its
  own process (``_common.ZenohRouter``; what ``zenohd`` runs, without its plugins), listening on
  ``tcp/127.0.0.1:<port>``; memd joins it as a Zenoh client (``skillmemo-memd --mode client
  --connect <router>``), so does every robot.  With ``--no-router`` memd is the router itself,
  as in docs/fleet.md's first deployment, and the robots are its clients;
* memd (``skillmemo-memd``, a subprocess), holding a bank of ``--entries`` entries at the start
  (d = 256, N = 5, L = 16, clustered around 64 skills); with ``--shards K`` (K >= 1), K
  ``skillmemo-memd --shard`` processes instead, used through ``ShardedMemory`` (without the
  router, shard ``a`` is the router and the others connect to it, as in docs/sharding.md);
* ``--robots`` robot processes.  A robot here is the memory traffic of ``skillmemo-robot``
  without its policy: the policy's compute (torch, pybullet) is not what is measured, and 32
  policies would not fit 2 cores.  Each uses the real client (``MemoryClient``, or
  ``ShardedMemory``) wrapped in the fleet robot's own write path (``study.fleet.RetriedWrites``
  with ``RobotWrites``: retried with the same request id, exactly once in memd), and does what
  ``SkillMemoPolicy`` does per chunk and per episode:
  - every ``--chunk-ms`` one retrieval (top-4, the bank's delta) with a ``--deadline-ms``
    deadline, the robots' chunks spread evenly over the period;
  - every ``--episode-s`` the end of an episode: ``feedback`` against the entries its reliable
    retrievals returned, the bank lookup (``list_banks``) and one ``insert`` of the episode's
    segments (``--segments``; by default chunks per episode x 8 executed actions / L).  A robot
    hands the episode's writes to a writer thread and keeps retrieving, so the retrieval rate is
    the load asked for whatever the writes cost.

Printed and written to ``--out`` (default bench/results/fleet.json), per configuration: every
robot's and the pooled p50 / p99 / max retrieval latency, deadline misses (no answer by the
deadline, or an answer later than it), unavailable and rejected counts; the writes sent,
acknowledged and present in the store at the end, read back through the admin API (every entry
id, paged), so a lost write is one acked and absent, checked, not assumed; memd's (each shard's)
and the router's CPU (process CPU seconds / wall: cores used) and peak RSS (psutil, and the
kernel's VmHWM).  Timing is the machine's: on a loaded machine it says little.  The baselines
are in the same run: with ``--router`` each configuration is also run without the router at the
same load (``--no-baseline`` skips it), so the router's cost is a ratio; with several
``--shards`` the table gives each against the first.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import string
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _common, when this file is loaded by path (tests)

from _common import ProcUsage, ZenohRouter, pct, read_line, save, verdict  # noqa: E402

from skillmemo.protocol import defaults, limits  # noqa: E402

BANK, FS = "fleet", "fleet-fs"
D, N, L = 256, 5, 16
TOP_N = defaults.TOP_N
DELTA = defaults.DELTA
SKILLS = 64  # cluster centres of the keys: retrievals near one are reliable
NEAR = 0.8  # share of a robot's queries near a known skill (the rest: novel states, unreliable)
SPREAD = 0.5  # noise around a centre: cos(query, entry) ~ 0.8, above delta
ACTIONS_PER_CHUNK = 8  # executed actions per chunk (ModelConfig.action_steps)


def skill_centres(seed: int) -> np.ndarray:
    """(SKILLS, d) the centres every process derives from the run's seed."""
    return np.random.default_rng([seed, 0]).normal(size=(SKILLS, D)).astype(np.float32)


def near(centres: np.ndarray, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, d) keys near random skill centres, and the centres' indices (n,)."""
    c = rng.integers(0, len(centres), n)
    return (centres[c] + SPREAD * rng.normal(size=(n, D))).astype(np.float32), c


def gates(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, L, N) gating profiles."""
    return rng.dirichlet(np.ones(N), size=(n, L)).astype(np.float32)


def shard_names(k: int) -> list[str]:
    return list(string.ascii_lowercase[:k])


def default_segments(episode_s: float, chunk_ms: float) -> int:
    return max(1, int(episode_s * 1000 / chunk_ms) * ACTIONS_PER_CHUNK // L)


# ------------------------------------------------------------------------------------ the robot
class EpisodeWriter(threading.Thread):
    """The end-of-episode writes of one robot, in order, off the retrieval loop: feedback on the
    entries used, the bank lookup and the insert of the episode's segments (what
    ``SkillMemoPolicy.end_episode`` sends), through ``RetriedWrites``."""

    def __init__(self, mem, robot_id: str, centres: np.ndarray, segments: int, seed: list[int]):
        super().__init__(name=f"{robot_id}-writes", daemon=True)
        self.mem, self.robot_id, self.centres, self.segments = mem, robot_id, centres, segments
        self.rng = np.random.default_rng(seed)  # this thread's own: a Generator is not thread-safe
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.c = Counter()
        self.acked_ids: list[int] = []
        self.rejected: list[str] = []

    def run(self) -> None:
        from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable
        from skillmemo.protocol.schema import Provenance

        while (job := self.jobs.get()) is not None:
            episode, used, success = job
            if used:
                self.c["feedback_sent"] += 1
                try:
                    self.c["feedback_found"] += self.mem.feedback(BANK, sorted(used), success)
                    self.c["feedback_acked"] += 1
                except MemoryUnavailable:
                    pass  # not delivered after every retry: RetriedWrites counts it
                except MemoryRejected as exc:
                    self.rejected.append(f"feedback of episode {episode}: {exc}")
            if not success:
                continue
            keys, c = near(self.centres, self.rng, self.segments)
            values = gates(self.rng, self.segments)
            now = time.time()
            prov = [Provenance(self.robot_id, f"skill-{int(ci)}", f"{self.robot_id}-{episode}@{s * L}", now) for s, ci in enumerate(c)]
            self.c["insert_calls"] += 1
            self.c["insert_sent"] += len(keys)
            try:
                if not any(b.name == BANK for b in self.mem.list_banks()):  # the policy's lookup before an insert
                    self.rejected.append(f"insert of episode {episode}: bank {BANK!r} not listed")
                    continue
                ids = self.mem.insert(BANK, keys, values, prov, FS)
                self.acked_ids += [int(i) for i in ids]
                self.c["insert_acked"] += len(ids)
            except MemoryUnavailable:
                pass  # counted by RetriedWrites (insert or list_banks undelivered)
            except MemoryRejected as exc:
                self.rejected.append(f"insert of episode {episode}: {exc}")


def robot_main(cfg: dict) -> int:
    """One robot process: warm up, say ``ready``, read the start time (``time.monotonic()``,
    shared by the processes of one machine) from stdin, run the schedule, print one JSON line."""
    from skillmemo.client.client import MemoryClient
    from skillmemo.client.session import ZenohArgs
    from skillmemo.client.sharded import ShardedMemory
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable
    from skillmemo.study.fleet import RetriedWrites, RobotWrites

    i, n = cfg["index"], cfg["robots"]
    rid = f"robot-{i + 1}"
    chunk, deadline, episode_s = cfg["chunk_ms"] / 1e3, cfg["deadline_ms"] / 1e3, cfg["episode_s"]
    zargs = ZenohArgs(mode="client", connect=[cfg["endpoint"]])
    writes = RobotWrites(write_timeout_s=cfg["write_timeout_s"], write_retries=cfg["write_retries"])
    if cfg["shards"]:
        raw = ShardedMemory(shard_names(cfg["shards"]), zenoh_args=zargs, timeout=writes.write_timeout_s)
    else:
        raw = MemoryClient(zenoh_args=zargs, timeout=writes.write_timeout_s)
    mem = RetriedWrites(raw, writes)
    centres = skill_centres(cfg["seed"])
    rng = np.random.default_rng([cfg["seed"], 1, i])
    writer = EpisodeWriter(mem, rid, centres, cfg["segments"], [cfg["seed"], 2, i])
    try:
        _warm_up(mem, centres, rng, cfg["ready_timeout_s"], rid)
        writer.start()
        print("ready", flush=True)
        t0 = float(sys.stdin.readline())
        t_end = t0 + cfg["duration_s"]
        lat: list[float] = []
        status: Counter = Counter()
        used: set[int] = set()
        skipped = episode = misses = 0
        slot = t0 + chunk * i / n  # the robots' chunks spread over the period
        next_episode = t0 + episode_s * (i + 1) / n  # and their episodes' ends over the episode
        cpu0 = time.process_time()
        while slot < t_end:
            now = time.monotonic()
            if now < slot:
                time.sleep(slot - now)
            if rng.random() < NEAR:
                q, _ = near(centres, rng, 1)
            else:
                q = rng.normal(size=(1, D)).astype(np.float32)  # a novel state: nothing near it
            t = time.perf_counter()
            try:
                [r] = mem.retrieve(BANK, q, TOP_N, FS, timeout=deadline)
            except MemoryUnavailable:
                st = "unavailable"  # no answer by the deadline: policy-only gating for this chunk
            except MemoryRejected as exc:
                st = f"rejected:{exc.code.value}"
            else:
                st = "partial" if getattr(r, "partial", False) else "ok"
                if r.reliable and r.values is not None:
                    used.update(int(x) for x in r.ids)  # what the policy fuses, and reports feedback on
            lat.append(time.perf_counter() - t)
            status[st] += 1
            misses += st not in ("ok", "partial") or lat[-1] > deadline  # no answer by the deadline, or a later one
            slot += chunk
            if slot >= next_episode and next_episode < t_end:
                writer.jobs.put((episode, used, bool(rng.random() < cfg["success_rate"])))
                used, episode = set(), episode + 1
                next_episode += episode_s
            behind = time.monotonic() - slot
            if behind > chunk:  # a whole chunk late (a starved process): those chunks are skipped, and said
                k = int(behind // chunk)
                skipped += k
                slot += k * chunk
        cpu = time.process_time() - cpu0
        writer.jobs.put(None)
        writer.join(cfg["drain_timeout_s"])
        lat_ms = np.asarray(lat) * 1e3
        out = {
            "robot": rid, "chunks": len(lat), "status": dict(status), "skipped_chunks": skipped, "episodes": episode,
            "deadline_misses": misses,
            "p50_ms": pct(lat_ms, 50) if lat else None, "p99_ms": pct(lat_ms, 99) if lat else None,
            "max_ms": float(lat_ms.max()) if lat else None, "lat_ms": [round(float(x), 4) for x in lat_ms],
            "cpu_s": cpu, "writes": dict(writer.c), "acked_ids": writer.acked_ids, "rejected_writes": writer.rejected,
            "undelivered": dict(mem.undelivered), "retried": dict(mem.retried),
            "writes_pending_at_exit": writer.is_alive(),
        }
        print(json.dumps(out), flush=True)
        return 0
    finally:
        mem.close()


def _warm_up(mem, centres, rng, timeout: float, rid: str) -> None:
    """Until this robot's session has routes to memd (every shard): the bank lookup and a whole
    retrieval answered.  RuntimeError after ``timeout`` s."""
    from skillmemo.protocol.errors import MemoryUnavailable

    t_end = time.monotonic() + timeout
    why = "no answer"
    while time.monotonic() < t_end:
        try:
            if any(b.name == BANK for b in mem.list_banks(timeout=2.0)):
                [r] = mem.retrieve(BANK, near(centres, rng, 1)[0], TOP_N, FS, timeout=2.0)
                if not getattr(r, "partial", False):
                    return
                why = f"partial answer (missing {r.missing})"
        except MemoryUnavailable as exc:
            why = str(exc)
        time.sleep(0.1)
    raise RuntimeError(f"{rid}: memd not reachable within {timeout:g} s: {why}")


# ------------------------------------------------------------------------------------ the fleet
def _wait_memory(mem, shards: int, timeout: float = 60.0) -> None:
    """Until the bench's own session reaches memd (every shard)."""
    from skillmemo.protocol.errors import MemoryUnavailable

    t_end = time.monotonic() + timeout
    while True:
        try:
            if shards:
                if all(mem.shards_alive(timeout=1.0).values()):
                    mem.list_banks(timeout=2.0)
                    return
            else:
                mem.list_banks(timeout=2.0)
                return
        except MemoryUnavailable as exc:
            if time.monotonic() > t_end:
                raise RuntimeError(f"memd not reachable from the bench within {timeout:g} s: {exc}") from None
        if time.monotonic() > t_end:
            raise RuntimeError(f"not every shard of {shard_names(shards)} alive within {timeout:g} s")
        time.sleep(0.2)


def _read_back(mem, shards: int) -> tuple[set[int], int, dict]:
    """Every entry id in the bank (the admin API, a page at a time), the outcomes reported on
    them (successes + outcome failures), and the bank's stats."""
    ids: set[int] = set()
    outcomes = 0
    offset = 0
    while True:
        page = mem.entries(BANK, offset=offset, limit=limits.MAX_LIST_LIMIT, timeout=60.0)
        ids.update(int(e.id) for e in page)
        outcomes += sum(int(e.successes) + int(e.outcome_failures) for e in page)
        if len(page) < limits.MAX_LIST_LIMIT:
            break
        offset += len(page)
    return ids, outcomes, mem.stats(BANK, timeout=30.0)


def run_phase(args, shards: int, via_router: bool, duration: float, workdir: Path, progress: bool = True) -> dict:
    """One configuration for ``duration`` s: its processes started, the fleet run, the store read
    back, every process stopped (whatever happens)."""
    from skillmemo.client.client import MemoryClient
    from skillmemo.client.session import ZenohArgs
    from skillmemo.client.sharded import ShardedMemory
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema, Provenance

    label = f"{'memd' if not shards else f'{shards} shard' + ('s' if shards > 1 else '')}, {'via router' if via_router else 'no router'}"
    work = Path(tempfile.mkdtemp(prefix=f"fleet-{shards}-{'r' if via_router else 'd'}-", dir=workdir))
    segments = args.segments or default_segments(args.episode_s, args.chunk_ms)
    episodes = math.ceil(duration / args.episode_s) + 1
    capacity = min(limits.MAX_CAPACITY, int((args.entries + args.robots * episodes * segments) * 1.2) + 1000)  # nothing pruned
    router = None
    memds: list[MemdProcess] = []
    robots: list[subprocess.Popen] = []
    logs = []
    admin = None
    try:
        if via_router:
            router = ZenohRouter(work / "router.log").start()
        if shards:
            for s in shard_names(shards):
                if via_router:
                    m = MemdProcess(work / f"shard-{s}", shard=s, router=router.endpoint)
                else:  # shard a is the router, the others connect to it (docs/sharding.md)
                    m = MemdProcess(work / f"shard-{s}", shard=s, extra_args=("--connect", memds[0].endpoint) if memds else ())
                memds.append(m.start())
        else:
            memds.append(MemdProcess(work / "memd", router=router.endpoint if via_router else None).start())
        endpoint = router.endpoint if via_router else memds[0].endpoint
        zargs = ZenohArgs(mode="client", connect=[endpoint])
        admin = ShardedMemory(shard_names(shards), zenoh_args=zargs, timeout=30.0) if shards else MemoryClient(zenoh_args=zargs, timeout=30.0)
        _wait_memory(admin, shards)
        admin.create_bank(BankSchema(BANK, D, N, L, FS, capacity=capacity, delta=DELTA))
        rng = np.random.default_rng([args.seed, 3])
        centres = skill_centres(args.seed)
        keys, c = near(centres, rng, args.entries)
        initial = set(int(x) for x in admin.insert(BANK, keys, gates(rng, args.entries),
                                                   [Provenance("seed", f"skill-{int(ci)}", f"seed@{j}") for j, ci in enumerate(c)], FS,
                                                   timeout=120.0))
        drain = (args.write_retries + 1) * (args.write_timeout + 1.0) * 3 + 10.0
        for i in range(args.robots):
            cfg = {"index": i, "robots": args.robots, "endpoint": endpoint, "shards": shards, "seed": args.seed,
                   "chunk_ms": args.chunk_ms, "deadline_ms": args.deadline_ms, "episode_s": args.episode_s, "duration_s": duration,
                   "segments": segments, "success_rate": args.success_rate, "write_timeout_s": args.write_timeout,
                   "write_retries": args.write_retries, "ready_timeout_s": args.ready_timeout, "drain_timeout_s": drain}
            log = open(work / f"robot-{i + 1}.log", "wb")
            logs.append(log)
            robots.append(subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--robot-worker", json.dumps(cfg)],
                                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True))
        t_ready = time.monotonic() + args.ready_timeout + 60
        for i, p in enumerate(robots):
            line = read_line(p, max(t_ready - time.monotonic(), 1.0), f"robot-{i + 1} (log {work / f'robot-{i + 1}.log'})")
            if line.strip() != "ready":
                raise RuntimeError(f"robot-{i + 1}: said {line!r} instead of ready")
        usage = [ProcUsage(m.proc.pid, f"memd {m.shard}" if m.shard else "memd") for m in memds]
        if router is not None:
            usage.append(ProcUsage(router.pid, "router"))
        t0 = time.monotonic() + 0.5
        for p in robots:
            p.stdin.write(f"{t0!r}\n")
            p.stdin.flush()
        time.sleep(max(t0 - time.monotonic(), 0))
        for u in usage:
            u.mark()
        t_end = t0 + duration
        from tqdm import tqdm

        with tqdm(total=round(duration), unit="s", desc=label, disable=not progress, leave=False) as bar:
            while (left := t_end - time.monotonic()) > 0:
                time.sleep(min(1.0, left))
                for u in usage:
                    u.sample()
                bar.n = min(round(time.monotonic() - t0), bar.total)
                bar.set_postfix_str(" ".join(f"{u.name} {(u.cpu1 - u.cpu0) / max(u.t1 - u.t0, 1e-9):.2f}c" for u in usage), refresh=True)
        procs = [u.result() for u in usage]
        outs = [_robot_result(p, drain + 60, label, i, work / f"robot-{i + 1}.log") for i, p in enumerate(robots)]
        present, outcomes, stats = _read_back(admin, shards)
        servers = ({s: (st or {}).get("server") for s, st in admin.stats(timeout=30.0)["shards"].items()} if shards
                   else {"memd": admin.server_stats(timeout=30.0)["server"]})
        alive = {m.shard or "memd": m.proc is not None and m.proc.poll() is None for m in memds}
    finally:
        if admin is not None:
            admin.close()
        for p in robots:
            if p.poll() is None:
                p.kill()
            p.wait()
        for log in logs:
            log.close()
        for m in reversed(memds):
            m.close()
        if router is not None:
            router.close()
    return _phase_result(args, label, shards, via_router, duration, segments, outs, initial, present, outcomes, stats, procs,
                         servers, alive)


def _robot_result(p: subprocess.Popen, timeout: float, label: str, i: int, log: Path) -> dict:
    """A robot's result line.  A robot that wrote its whole result and then exited abnormally
    (seen once in ~60 exits on the loaded machine: SIGABRT, "FATAL: exception not rethrown",
    a native thread entering Python during interpreter shutdown) keeps its result, with its exit
    status and log tail said; any other failure is an error naming the robot."""
    out, _ = p.communicate(timeout=timeout)
    lines = out.strip().splitlines()
    try:
        res = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        res = None
    if not isinstance(res, dict) or "chunks" not in res:
        raise RuntimeError(f"{label}: robot-{i + 1} exited with {p.returncode} without its result (stdout {out[-300:]!r}); "
                           f"its log {log}: {log.read_text(errors='replace')[-2000:]}")
    res["exit_status"] = p.returncode
    if p.returncode != 0:
        res["exit_log"] = log.read_text(errors="replace")[-500:]
    return res


def _phase_result(args, label, shards, via_router, duration, segments, outs, initial, present, outcomes, stats, procs,
                  servers, alive) -> dict:
    lat = np.concatenate([np.asarray(o.pop("lat_ms"), np.float64) for o in outs]) if outs else np.zeros(0)
    acked_list = [i for o in outs for i in o.pop("acked_ids")]
    acked = set(acked_list)
    status: Counter = Counter()
    w: Counter = Counter()
    undelivered: Counter = Counter()
    for o in outs:
        status.update(o["status"])
        w.update(o["writes"])
        undelivered.update(o["undelivered"])
    chunks = sum(o["chunks"] for o in outs)
    memd = [p for p in procs if p["name"] != "router"]
    router = next((p for p in procs if p["name"] == "router"), None)
    return {
        "label": label, "shards": shards, "via_router": via_router, "duration_s": duration, "robots": len(outs),
        "chunk_ms": args.chunk_ms, "deadline_ms": args.deadline_ms, "episode_s": args.episode_s, "segments_per_episode": segments,
        "pooled": {"retrievals": chunks, "answered_or_typed_error": sum(status.values()), "status": dict(status),
                   "p50_ms": pct(lat, 50) if lat.size else None, "p99_ms": pct(lat, 99) if lat.size else None,
                   "max_ms": float(lat.max()) if lat.size else None,
                   "deadline_misses": sum(o["deadline_misses"] for o in outs),
                   "unavailable": status.get("unavailable", 0), "partial": status.get("partial", 0),
                   "rejected": sum(v for k, v in status.items() if k.startswith("rejected")),
                   "skipped_chunks": sum(o["skipped_chunks"] for o in outs),
                   "worst_robot_p99_ms": max((o["p99_ms"] for o in outs if o["p99_ms"] is not None), default=None)},
        "per_robot": outs,
        "writes": {
            "insert_calls": w["insert_calls"], "entries_sent": w["insert_sent"], "entries_acked": w["insert_acked"],
            "acked_ids_unique": len(acked), "acked_ids_repeated": len(acked_list) - len(acked),
            "initial_entries": len(initial), "entries_present": len(present), "stats_entries": int(stats["entries"]),
            "lost": len(acked - present), "lost_sample": sorted(acked - present)[:10],
            "unacked_present": len(present - acked - initial),  # committed though no robot got the ack (a reply lost after every retry)
            "initial_lost": len(initial - present),
            "prunes": stats.get("prunes"),
            "feedback_sent": w["feedback_sent"], "feedback_acked": w["feedback_acked"], "feedback_found": w["feedback_found"],
            "outcomes_in_store": outcomes, "feedback_lost": max(w["feedback_found"] - outcomes, 0),
            "undelivered": dict(undelivered), "rejected": [r for o in outs for r in o["rejected_writes"]],
            "robots_with_writes_pending": sum(bool(o["writes_pending_at_exit"]) for o in outs),
        },
        "processes": {"memd": memd, "router": router,
                      "memd_cores": sum(p["cores"] or 0.0 for p in memd), "memd_peak_rss_mb": max(p["peak_rss_mb"] for p in memd),
                      "robots_cpu_s": sum(o["cpu_s"] for o in outs)},
        "servers": servers, "memd_alive_at_end": alive,
    }


# ------------------------------------------------------------------------------------ the report
def _ms(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def _ratio(a, b) -> str:
    return "-" if a is None or not b else f"{a / b:.2f}x"


def phase_lines(r: dict, per_robot: bool = True) -> list[str]:
    p, w, pr = r["pooled"], r["writes"], r["processes"]
    dl = r["deadline_ms"]
    lines = [f"--- {r['label']}: {r['robots']} robots, a retrieval every {r['chunk_ms']:g} ms (deadline {dl:g} ms), "
             f"an episode every {r['episode_s']:g} s ({r['segments_per_episode']} segments), {r['duration_s']:g} s"]
    if per_robot:
        lines.append("  robot       chunks   p50 ms   p99 ms   max ms  misses  unavail  rejected  episodes  acked")
        for o in r["per_robot"]:
            st = o["status"]
            lines.append(f"  {o['robot']:<10s} {o['chunks']:7d} {_ms(o['p50_ms']):>8s} {_ms(o['p99_ms']):>8s} {_ms(o['max_ms']):>8s} "
                         f"{o['deadline_misses']:7d} {st.get('unavailable', 0):8d} {sum(v for k, v in st.items() if k.startswith('rejected')):9d} "
                         f"{o['episodes']:9d} {o['writes'].get('insert_acked', 0):6d}")
    worst = p["worst_robot_p99_ms"]
    lines += [
        f"  pooled: {p['retrievals']} retrievals, p50 {_ms(p['p50_ms'])} ms, p99 {_ms(p['p99_ms'])} ms, max {_ms(p['max_ms'])} ms; "
        f"{p['deadline_misses']} deadline misses ({p['unavailable']} unavailable, {p['rejected']} rejected, "
        f"{p['deadline_misses'] - p['unavailable'] - p['rejected']} answered after the deadline), {p['partial']} partial, "
        f"{p['skipped_chunks']} chunks skipped; every retrieval answered or a typed error: "
        f"{'yes' if p['answered_or_typed_error'] == p['retrievals'] else 'NO'}",
        f"  every robot's p99 under the {dl:g} ms deadline (worst {_ms(worst)} ms): {verdict(worst if worst is not None else math.inf, dl)}",
        f"  writes: inserts {w['entries_sent']} entries sent in {w['insert_calls']} calls, {w['entries_acked']} acked, "
        f"{w['entries_acked'] - w['lost']} of them present in the store ({w['stats_entries']} entries in all, {w['initial_entries']} at the start); "
        f"lost {w['lost']} [target 0: {verdict(w['lost'], 0)}]; feedback {w['feedback_sent']} sent, {w['feedback_acked']} acked "
        f"({w['feedback_found']} outcomes), {w['outcomes_in_store']} outcomes in the store, lost {w['feedback_lost']}; "
        f"undelivered {w['undelivered'] or 0}; refused {len(w['rejected'])}; committed without an ack {w['unacked_present']}; "
        f"robots with writes still pending at exit {w['robots_with_writes_pending']}",
    ]
    for m in pr["memd"] + ([pr["router"]] if pr["router"] else []):
        lines.append(f"  {m['name']:<7s} CPU {m['cpu_s']:.1f} s / {m['wall_s']:.0f} s = {m['cores']:.3f} cores; peak RSS {m['peak_rss_mb']:.0f} MB "
                     f"in the run (VmHWM {m['hwm_rss_mb'] or 0:.0f} MB)")
    lines.append(f"  robots' processes: {pr['robots_cpu_s']:.1f} CPU s in all; memd alive at the end: {r['memd_alive_at_end']}")
    bad = [o for o in r["per_robot"] if o["exit_status"] != 0]
    if bad:
        lines.append("  robots that exited abnormally after writing their results: "
                     + "; ".join(f"{o['robot']} status {o['exit_status']} ({o['exit_log'].strip()[-120:]!r})" for o in bad))
    return lines


def comparison_lines(results: list[dict]) -> list[str]:
    lines = []
    by = {(r["shards"], r["via_router"]): r for r in results}
    for (k, routed), r in by.items():
        base = by.get((k, False))
        if routed and base is not None:
            a, b = r["pooled"], base["pooled"]
            ra = r["processes"]["router"]
            lines.append(f"router's cost ({r['label']} / {base['label']}, same load): p50 {_ratio(a['p50_ms'], b['p50_ms'])}, "
                         f"p99 {_ratio(a['p99_ms'], b['p99_ms'])}, memd CPU {_ratio(r['processes']['memd_cores'], base['processes']['memd_cores'])}; "
                         f"the router itself {ra['cores']:.3f} cores, peak RSS {ra['peak_rss_mb']:.0f} MB")
    if len({r["shards"] for r in results}) > 1:
        lines.append("shards  topology     p50 ms  p99 ms  max ms  misses  lost  memd cores  peak RSS MB  router cores  p50 / first  memd CPU / first")
        first = {}
        for r in results:
            f = first.setdefault(r["via_router"], r)
            p = r["pooled"]
            ra = r["processes"]["router"]
            lines.append(f"{r['shards'] or 'memd':>6} {'router' if r['via_router'] else 'no router':<11s} {_ms(p['p50_ms']):>7s} {_ms(p['p99_ms']):>7s} "
                         f"{_ms(p['max_ms']):>7s} {p['deadline_misses']:7d} {r['writes']['lost']:5d} {r['processes']['memd_cores']:11.3f} "
                         f"{r['processes']['memd_peak_rss_mb']:12.0f} {(ra['cores'] if ra else 0.0):13.3f} "
                         f"{_ratio(p['p50_ms'], f['pooled']['p50_ms']):>12s} {_ratio(r['processes']['memd_cores'], f['processes']['memd_cores']):>17s}")
    return lines


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=32, help="robot processes (default 32)")
    ap.add_argument("--duration", type=float, default=600.0, help="seconds each configuration runs (default 600)")
    ap.add_argument("--chunk-ms", type=float, default=100.0, help="one retrieval per robot every this many ms (default 100)")
    ap.add_argument("--episode-s", type=float, default=10.0, help="one episode's writes per robot every this many s (default 10)")
    ap.add_argument("--deadline-ms", type=float, default=20.0, help="each retrieval's deadline, ms (default 20)")
    ap.add_argument("--router", action=argparse.BooleanOptionalAction, default=True,
                    help="through one Zenoh router that memd and the robots join as clients (default); --no-router: memd is the router")
    ap.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="with --router, run each configuration without the router too, at the same load (default on)")
    ap.add_argument("--baseline-duration", type=float, default=None, help="seconds of the no-router baseline (default --duration)")
    ap.add_argument("--shards", type=int, nargs="+", default=[0], metavar="K",
                    help="0: one memd (default); K >= 1: K memd shards through ShardedMemory; several: one run each, one table")
    ap.add_argument("--entries", type=int, default=1000, help="entries in the bank at the start (default 1000)")
    ap.add_argument("--segments", type=int, default=0,
                    help="segments inserted per episode (default: chunks per episode x 8 executed actions / L=16)")
    ap.add_argument("--success-rate", type=float, default=1.0, help="share of episodes that succeed and insert (default 1)")
    ap.add_argument("--write-timeout", type=float, default=2.0, help="each write attempt's deadline, s (RobotWrites' default 2)")
    ap.add_argument("--write-retries", type=int, default=3, help="retries of an unanswered write (RobotWrites' default 3)")
    ap.add_argument("--ready-timeout", type=float, default=180.0, help="seconds a robot may take to reach memd at the start")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON results (default bench/results/fleet.json)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--per-robot", action=argparse.BooleanOptionalAction, default=True, help="print one line per robot (default on)")
    ap.add_argument("--robot-worker", default=None, help=argparse.SUPPRESS)  # a robot process (the bench starts them)
    return ap


def check_args(ap: argparse.ArgumentParser, args) -> None:
    if args.robots < 1 or args.duration <= 0 or args.chunk_ms <= 0 or args.episode_s <= 0 or args.deadline_ms <= 0:
        ap.error("--robots, --duration, --chunk-ms, --episode-s and --deadline-ms must be positive")
    if args.deadline_ms >= args.chunk_ms:
        ap.error(f"--deadline-ms {args.deadline_ms:g} must be below --chunk-ms {args.chunk_ms:g} (one retrieval per chunk)")
    if any(not 0 <= k <= 26 for k in args.shards):
        ap.error(f"--shards {args.shards}: each K in 0..26")
    if not 0 <= args.success_rate <= 1:
        ap.error("--success-rate must be in [0, 1]")
    if args.entries < TOP_N or args.segments < 0:
        ap.error(f"--entries must be >= {TOP_N} and --segments >= 0")


def run(args, progress: bool = True) -> dict:
    """Every configuration the flags ask for, one after the other; the results and the report."""
    results = []
    with tempfile.TemporaryDirectory(prefix="skillmemo-bench-fleet-") as tmp:
        load0 = os.getloadavg()
        for k in args.shards:
            results.append(run_phase(args, k, args.router, args.duration, Path(tmp), progress))
            if args.router and args.baseline:
                results.append(run_phase(args, k, False, args.baseline_duration or args.duration, Path(tmp), progress))
        load1 = os.getloadavg()
    lines = [f"load average (1 min) at start {load0[0]:.2f}, at end {load1[0]:.2f} (timing on a loaded machine says little)"]
    for r in results:
        lines += phase_lines(r, args.per_robot)
    lines += comparison_lines(results)
    return {"args": {k: v for k, v in vars(args).items() if k != "robot_worker"}, "loadavg_start": load0, "loadavg_end": load1,
            "results": results, "report": lines}


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.robot_worker is not None:
        return robot_main(json.loads(args.robot_worker))
    check_args(ap, args)
    res = run(args, progress=not args.no_progress)
    print("\n".join(res["report"]))
    print(f"wrote {save('fleet', res, args.out)}")
    ok = all(r["writes"]["lost"] == 0 and r["pooled"]["answered_or_typed_error"] == r["pooled"]["retrievals"] for r in res["results"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
