"""Print the figures in bench/results/*.json as the Markdown tables BENCHMARKS.md quotes.

    python bench/summarize.py
"""

from __future__ import annotations

import json
from pathlib import Path

RES = Path(__file__).resolve().parent / "results"


def _load(name):
    p = RES / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _ok(v, target, lower=True):
    return "meets" if (v <= target if lower else v >= target) else "**misses**"


def memory(d) -> list[str]:
    e, ew, rt, ss = d["echo"], d.get("echo_worker_handover"), d["retrieve_roundtrip"], d["server_side_retrieve"]
    tp, ins, st, b2 = d["throughput_8_clients"], d["single_insert_ack"], d["startup_100k_s"], d.get("blas2")
    rows = [
        "| figure | measured | target | |",
        "|---|---|---|---|",
        f"| bare Zenoh echo, {d['sizes']['request_bytes']} B -> {d['sizes']['reply_bytes']} B (baseline) | p50 {e['p50_us']:.0f} us, p99 {e['p99_us']:.0f} us | | |",
    ]
    if ew:
        rows.append(f"| echo through a worker-thread hand-over, as memd does (baseline) | p50 {ew['p50_us']:.0f} us, p99 {ew['p99_us']:.0f} us | | |")
    rows += [
        f"| retrieval round trip, MemoryClient -> memd | p50 {rt['p50_us']:.0f} us ({d['roundtrip_ratio_p50']:.2f}x echo), p99 {rt['p99_us']:.0f} us | p50 <= 1.25x echo; p99 <= 2 ms | {_ok(d['roundtrip_ratio_p50'], 1.25)}; {_ok(rt['p99_us'], 2000)} |",
        f"| server-side retrieval (queue + decode + search + encode + reply) | p50 {ss['p50']:.0f} us, p99 {ss['p99']:.0f} us | p50 <= 100 us | {_ok(ss['p50'], 100)} |",
        f"| same search in-process, no transport | p50 {d['inprocess_retrieve']['p50_us']:.0f} us, p99 {d['inprocess_retrieve']['p99_us']:.0f} us | | |",
        f"| 8 concurrent client processes | {tp['qps']:.0f} retrievals/s (client p50 {tp['client_p50_us'] / 1e3:.1f} ms)"
        + (f"; a bare echo served alike {tp['echo_worker']['qps']:.0f}/s, memd / echo {tp['ratio_to_echo']:.2f}" if "ratio_to_echo" in tp else "")
        + f" | >= 3000/s | {_ok(tp['qps'], 3000, False)} |",
        f"| durable single insert, acknowledged after commit | p50 {ins['p50_us'] / 1e3:.2f} ms, p99 {ins['p99_us'] / 1e3:.2f} ms | p50 <= 5 ms | {_ok(ins['p50_us'], 5000)} |",
        f"| batched insert over the wire (5 x 5000) | {d['batch_insert_entries_per_s']:.0f} entries/s | >= 20000/s | {_ok(d['batch_insert_entries_per_s'], 20000, False)} |",
        f"| start-up with 100,000 stored entries (process to first answer) | {st['process_to_ready']:.2f} s (store load {st['load_only']:.2f} s) | <= 3 s | {_ok(st['process_to_ready'], 3)} |",
    ]
    if b2:
        rows.append(f"| the same with 2 BLAS threads in memd | round trip p99 {b2['retrieve_roundtrip']['p99_us']:.0f} us, 8 clients {b2['throughput_8_clients']['qps']:.0f}/s | | 1 thread is the default |")
    return rows


def policy(d) -> list[str]:
    rows = ["| figure | measured | target | |", "|---|---|---|---|"]
    for n, r in d["inference"].items():
        rows.append(f"| chunk inference, {n}, {r['ddim_steps']} DDIM steps, 1 thread | p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms | p50 <= 20 ms (N=5) | {_ok(r['p50_ms'], 20) if n == 'N=5' else ''} |")
    f = d["fusion"]
    rows += [
        f"| fusion math alone | {f['fusion_math']['p50_ms'] * 1e3:.0f} us = {f['overhead_fusion_math_pct']:.2f}% of a chunk | <= 5% | {_ok(f['overhead_fusion_math_pct'], 5)} |",
        f"| chunk with in-process memory, inline (paired) | +{f['overhead_inline_paired_pct']:.1f}% | <= 5% | {_ok(f['overhead_inline_paired_pct'], 5)} |",
        f"| chunk with in-process memory, through the deadline thread (paired) | +{f['overhead_threaded_paired_pct']:.1f}% | | |",
    ]
    fr = d.get("fusion_remote")
    if fr:
        rows.append(f"| chunk with a real memd on this machine (network included) | +{fr['overhead_total_paired_pct']:.1f}% wall, client CPU +{fr['overhead_client_cpu_pct']:.1f}%; round trip p50 {fr['retrieval_round_trip']['p50_ms']:.1f} ms | (network excluded by the target) | |")
    for k, v in d["training"].items():
        rows.append(f"| training, {k}, batch {v['batch_size']} | {v['samples_per_s']:.0f} samples/s | | |")
    return rows


def sim(d) -> list[str]:
    so, cam, ex = d["state_only"], d["camera"], d["expert"]
    return [
        "| figure | measured | target | |",
        "|---|---|---|---|",
        f"| control steps/s, state only, 1 core | {so['steps_per_s_cpu']:.0f} (CPU time), {so['steps_per_s_wall']:.0f} (wall) | >= 300 | {_ok(so['steps_per_s_cpu'], 300, False)} |",
        f"| the same, raw physics baseline per control step | {so['raw_physics_ms_per_step_cpu']:.2f} ms (env overhead {so['overhead_ratio_vs_raw_physics']:.2f}x) | | |",
        f"| control steps/s with the 96 px camera | {cam['steps_per_s_cpu']:.0f} | | |",
        f"| expert episode wall time | median {ex['episode_wall_s_median']:.2f} s, p90 {ex['episode_wall_s_p90']:.2f} s, max {ex['episode_wall_s_max']:.2f} s | <= 1 s | {_ok(ex['episode_wall_s_max'], 1)} |",
        f"| expert success in the bench | {ex['success_rate'] * 100:.0f}% of {ex['episodes']} (min pair {ex['min_pair_rate'] * 100:.0f}%) | >= 95% per pair | {_ok(ex['min_pair_rate'], 0.95, False)} |",
        f"| render, low-poly vs original UR meshes, 96 px | {d['render']['low_poly_96px_ms_cpu']:.1f} vs {d['render']['original_meshes_96px_ms_cpu']:.1f} ms | | |",
    ]


def main() -> int:
    for name, fn in (("memory", memory), ("policy", policy), ("sim", sim)):
        d = _load(name)
        if d is None:
            continue
        print(f"\n### {name} (bench/results/{name}.json, {d.get('when', '?')})\n")
        print("\n".join(fn(d)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
