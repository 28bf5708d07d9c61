"""bench/bench_fleet.py end to end, small: a Zenoh router, memd (or two shards) behind it as its
Zenoh clients, two robot processes through it, every endpoint an explicit tcp/127.0.0.1 one and
multicast scouting off.  What is checked is what the bench promises, not its speed: no write
acknowledged and lost (read back from the store), every retrieval answered or refused with a
typed error, the counts adding up; no timing bound (the bench measures those)."""

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("psutil")  # the bench extra: the bench reads memd's and the router's CPU and RSS with it

_PATH = Path(__file__).resolve().parents[2] / "bench" / "bench_fleet.py"
_spec = importlib.util.spec_from_file_location("skillmemo_bench_fleet", _PATH)
fleet = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fleet)

TYPED = {"ok", "partial", "unavailable"}  # and "rejected:<code>": memd's typed refusals


def _run(tmp_path, *flags) -> list[dict]:
    out = tmp_path / "fleet.json"
    # writes get 10 s an attempt: a slow machine delays them, it does not make them undelivered
    rc = fleet.main(["--robots", "2", "--duration", "4", "--episode-s", "1", "--entries", "200", "--write-timeout", "10",
                     "--no-baseline", "--no-progress", "--out", str(out), *flags])
    res = json.loads(out.read_text())["results"]
    assert rc == 0, res
    return res


def _check(r: dict, shards: int) -> None:
    assert r["via_router"] and r["shards"] == shards and r["robots"] == 2
    assert r["processes"]["router"]["pid"] and all(m["pid"] for m in r["processes"]["memd"])
    assert len(r["processes"]["memd"]) == max(shards, 1)
    assert all(r["memd_alive_at_end"].values())
    p = r["pooled"]
    assert p["retrievals"] > 0 and p["answered_or_typed_error"] == p["retrievals"]
    for o in r["per_robot"]:
        assert sum(o["status"].values()) == o["chunks"] > 0
        assert all(k in TYPED or k.startswith("rejected:") for k in o["status"]), o["status"]
        assert o["episodes"] >= 1 and not o["writes_pending_at_exit"]
    w = r["writes"]
    assert w["insert_calls"] > 0 and w["entries_sent"] > 0
    assert w["lost"] == 0 and w["initial_lost"] == 0, w
    assert w["entries_acked"] == w["entries_sent"] == w["acked_ids_unique"] and w["acked_ids_repeated"] == 0, w
    assert w["stats_entries"] == w["entries_present"] == w["initial_entries"] + w["entries_acked"], w  # nothing twice, nothing pruned
    assert w["unacked_present"] == 0 and w["rejected"] == [] and w["undelivered"] == {}, w
    assert w["feedback_acked"] == w["feedback_sent"] and w["feedback_lost"] == 0
    assert w["outcomes_in_store"] == w["feedback_found"]  # every reported outcome counted once


def test_two_robots_through_a_router_lose_no_write(tmp_path):
    [r] = _run(tmp_path)
    _check(r, 0)


def test_two_robots_on_two_shards_through_a_router_lose_no_write(tmp_path):
    [r] = _run(tmp_path, "--shards", "2")
    _check(r, 2)
