"""The study's report: tables with 95% intervals, plots, and which claims the data supports.

Reads the result files an :class:`~.experiment.Experiment` wrote, through the types that wrote
them (:class:`~.layout.ResultLayout`'s readers), and produces, in the same folder, ``report.md``, ``summary.json`` and PNG figures.  Rates are pooled over training seeds
(successes / episodes) with a Wilson interval; per-seed rates are listed beside them.  A
difference between two methods is called *supported* only when their 95% intervals do not
overlap, or when the 95% interval of the *paired* difference (the same task, layout seed and
training seed under both methods; Newcombe's score interval) excludes zero; otherwise the report
says the data does not resolve it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from skillmemo.sim_bridge.evaluate import LOW_FUSED_SHARE, EvalReport, fused_note, fused_share

from .common import fleet_summary, save_figure, status_sum
from .layout import METHODS, FleetRun, ResultLayout
from .stats import paired_difference, wilson_interval

GROUPS = ("seen", "unseen", "all")
# (A, B): A - B.  skillmemo - egts is memory on against memory off for the same checkpoint.
COMPARISONS = (("skillmemo", "egts"), ("skillmemo", "dp"), ("egts", "dp"))


def _layout(res: "Path | ResultLayout") -> ResultLayout:
    return res if isinstance(res, ResultLayout) else ResultLayout(Path(res))


def pooled(reports: list[EvalReport], group: str) -> dict:
    sums = [r.group_summary() for r in reports]
    s = sum(x[group]["successes"] for x in sums if group in x)
    n = sum(x[group]["episodes"] for x in sums if group in x)
    lo, hi = wilson_interval(s, n) if n else (0.0, 0.0)
    return {"successes": s, "episodes": n, "rate": s / n if n else None, "ci": [lo, hi],
            "per_seed": [x[group]["rate"] for x in sums if group in x]}


def compare(a: dict, b: dict) -> str:
    """'higher' / 'lower' when the intervals do not overlap, else 'unresolved'."""
    if a["rate"] is None or b["rate"] is None:
        return "unresolved"
    if a["ci"][0] > b["ci"][1]:
        return "higher"
    if a["ci"][1] < b["ci"][0]:
        return "lower"
    return "unresolved"


def _pct(x: dict) -> str:
    if x["rate"] is None:
        return "-"
    return f"{100 * x['rate']:.1f}% [{100 * x['ci'][0]:.0f}, {100 * x['ci'][1]:.0f}] (n={x['episodes']})"


def summarise(res: "Path | ResultLayout", cfg) -> dict:
    lay = _layout(res)
    out: dict[str, Any] = {"splits": {}, "per_task": {}}
    for split in cfg.splits:
        rows: dict[str, dict] = {}
        tasks: dict[str, dict] = {}
        for method in METHODS:
            reps = [r for r in (lay.load_eval(split, method, s) for s in cfg.seeds) if r]
            if not reps:
                continue
            rows[method] = {g: pooled(reps, g) for g in GROUPS}
            per: dict[str, list] = {}
            for r in reps:
                for t in r.tasks:
                    per.setdefault(t.task, [0, 0, t.group])
                    per[t.task][0] += t.successes
                    per[t.task][1] += t.episodes
            for t, (s, n, g) in per.items():
                lo, hi = wilson_interval(s, n)
                tasks.setdefault(t, {"group": g})[method] = {"successes": s, "episodes": n, "rate": s / n, "ci": [lo, hi]}
        for method, r in rows.items():  # of the chunks memory was queried for, the share it was fused in
            reps = [x for x in (lay.load_eval(split, method, s) for s in cfg.seeds) if x]
            r["fused"] = fused_share([t.memory for x in reps for t in x.tasks])
        out["splits"][split] = rows
        out["per_task"][split] = tasks
        out.setdefault("paired", {})[split] = _paired(lay, split, cfg.seeds)
        out.setdefault("memory_use", {})[split] = _memory_use(lay, split, cfg.seeds)
    out["diagnostics"] = {}
    for split in cfg.splits:
        ds = [d for d in (lay.load_diagnostics(split, sd) for sd in cfg.seeds) if d]
        if ds:
            flat = [_diag_metrics(d) for d in ds]
            out["diagnostics"][split] = {"seeds": [d["seed"] for d in ds], **{k: _mean([f[k] for f in flat]) for k in flat[0]}}
    pre = {f"{split} {m} s{sd}": _precheck_row(p) for split in cfg.splits for m in ("dp", "egts") for sd in cfg.seeds
           if (p := lay.load_precheck(split, m, sd)) is not None}
    if pre:  # (results written before the pre-check stage existed have none, and no key)
        out["prechecks"] = pre
    choice = lay.load_fusion_choice()
    out["fusion_choice"] = choice.to_json() if choice else None
    abl = {}
    for n in cfg.expert_counts:
        reps = [r for r in (lay.load_ablation(n, s) for s in cfg.seeds) if r]
        lat = lay.load_latency(n)
        if reps:
            abl[str(n)] = {**{g: pooled(reps, g) for g in GROUPS}, "chunk_p50_ms": lat.chunk_p50_ms if lat else None}
    out["ablation_experts"] = abl
    out["fleet"] = fleet_summary(lay.load_fleet())
    run = lay.load_run()
    out["wall_seconds"] = run.wall_seconds if run else None
    loads = [i["load"] for i in (run.invocations if run else []) if i.get("load") is not None]
    out["load"] = max(loads) if loads else None  # the highest 1-minute load average any invocation ended at
    out["cpus"] = next((i["cpus"] for i in (run.invocations if run else []) if i.get("cpus")), None)
    out["claims"] = _claims(out)
    return out


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _diag_metrics(d: dict) -> dict:
    """The report's figures of one diagnostics file (policy_client/analysis.py), flat."""
    r, sens = d["routing"], d["sensitivity"]
    mem = sens.get("memory", {})
    return {"mi_top1_task_bits": r["mi_top1_task_bits"], "task_entropy_bits": r["task_entropy_bits"],
            "mi_top1_progress_bits": r.get("mi_top1_progress_bits"), "mean_top1_prob": r["mean_top1_prob"],
            **{k: sens[k] for k in ("d_noise", "d_swap", "d_expert_mean", "weight_l1_swap")},
            **{k: mem.get(k) for k in ("d_memory", "weight_l1_memory", "reliable_fraction")}}


def _precheck_row(p: dict) -> dict:
    """The report's figures of one pre-check file (policy_client.diagnostics.precheck), each a
    ``{"mean", "lo", "hi"}`` 95% bootstrap interval, or None where the file has no unseen pairs."""
    def mi(part):
        return None if part is None else {**part["mi_top1_task_bits"], "h": part["task_entropy_bits"]["mean"]}

    p3 = p.get("P3", {})
    return {"split": p["split"], "seed": p["seed"], "p0_held": p["P0"]["held"], "p0_unseen": p["P0"].get("unseen"),
            "p1_held": mi(p["P1"]["held"]), "p1_unseen": mi(p["P1"].get("unseen")),
            "p2_swap_over_noise": p["P2"]["swap_over_noise"], "p2_memory_over_noise": p["P2"]["memory_over_noise"],
            "p3_held": p3["held"]["diff"], "p3_unseen": p3["unseen"]["diff"] if "unseen" in p3 else None,
            "p3_unseen_passes": p3["unseen"]["passes"] if "unseen" in p3 else None}


def _outcomes(rep: EvalReport, group: str) -> dict[tuple, bool]:
    """(task, layout seed) -> success, for the tasks of ``group`` in one evaluation."""
    out = {}
    for t in rep.tasks:
        if group != "all" and t.group != group:
            continue
        out.update({(t.task, sd): ok for sd, ok in t.outcomes().items()})
    return out


def _paired(lay: ResultLayout, split: str, seeds) -> dict:
    """Matched-episode differences for each comparison and group, pooled and per training seed."""
    out: dict[str, dict] = {}
    for a, b in COMPARISONS:
        for g in GROUPS:
            pairs, per_seed = [], []
            for sd in seeds:
                ra, rb = lay.load_eval(split, a, sd), lay.load_eval(split, b, sd)
                if not ra or not rb:
                    continue
                oa, ob = _outcomes(ra, g), _outcomes(rb, g)
                p = [(oa[k], ob[k]) for k in sorted(oa.keys() & ob.keys())]
                if p:
                    pairs += p
                    per_seed.append(sum(x - y for x, y in p) / len(p))
            if pairs:
                d = paired_difference(pairs)
                out[f"{a}-{b}/{g}"] = {**d, "per_seed": per_seed, "a": a, "b": b, "group": g}
    return out


def _memory_use(lay: ResultLayout, split: str, seeds) -> dict:
    """What the memory did during the test episodes: status of every chunk's retrieval, by group."""
    out: dict[str, dict] = {}
    for method in ("egts", "skillmemo"):
        reps = [r for r in (lay.load_eval(split, method, sd) for sd in seeds) if r]
        tasks = [t for r in reps for t in r.tasks if t.memory]
        for g in GROUPS:
            mems = [t.memory for t in tasks if g == "all" or t.group == g]
            chunks = sum(m["chunks"] for m in mems)
            used = sum(m["used_fraction"] * m["chunks"] for m in mems)
            sim_w = sum(m["mean_similarity"] * m["chunks"] for m in mems if m.get("mean_similarity") is not None)
            ms = [m["chunk_ms_p50"] for m in mems if m.get("chunk_ms_p50") is not None]
            status = status_sum(mems)
            if chunks:
                out[f"{method}/{g}"] = {"chunks": chunks, "status": status, "used_fraction": used / chunks,
                                        "mean_similarity": sim_w / chunks if method == "skillmemo" else None,
                                        "chunk_ms_p50": float(sorted(ms)[len(ms) // 2]) if ms else None}
    return out


def _claims(s: dict) -> list[str]:
    out = []
    for split, rows in s["splits"].items():
        for g in ("unseen", "seen", "all"):
            for a, b in COMPARISONS:
                if a not in rows or b not in rows or rows[a][g]["rate"] is None or rows[b][g]["rate"] is None:
                    continue
                ra, rb = rows[a][g], rows[b][g]
                c = compare(ra, rb)
                pd = s.get("paired", {}).get(split, {}).get(f"{a}-{b}/{g}")
                head = f"{split}/{g}: {a} {100 * ra['rate']:.1f}% vs {b} {100 * rb['rate']:.1f}%"
                if pd and pd["diff"] is not None:
                    lo, hi = pd["ci"]
                    paired = (f"paired difference {100 * pd['diff']:+.1f} pts [{100 * lo:+.1f}, {100 * hi:+.1f}] over "
                              f"{pd['n']} matched episodes")
                    if lo > 0 or hi < 0:
                        out.append(f"{head}: {a} is {'higher' if lo > 0 else 'lower'} ({paired}; "
                                   f"{'the unpaired intervals do not overlap either' if c != 'unresolved' else 'the unpaired intervals overlap'}).")
                        continue
                    out.append(f"{head}: not resolved ({paired} includes 0).")
                elif c != "unresolved":
                    out.append(f"{head}: {a} is {c} (the 95% intervals do not overlap).")
                else:
                    out.append(f"{head}: the 95% intervals overlap, so this data does not show a difference.")
    return out


# ---------------------------------------------------------------------------- plots
def plots(res: "Path | ResultLayout", s: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    lay = _layout(res)
    made = []
    # success bars
    splits = [sp for sp, rows in s["splits"].items() if rows]
    if splits:
        fig, axes = plt.subplots(1, len(splits), figsize=(max(6.0, 4.5 * len(splits)), 3.6), squeeze=False)
        colors = {"dp": "#8c8c8c", "egts": "#4c72b0", "skillmemo": "#dd8452"}
        for ax, sp in zip(axes[0], splits):
            rows = s["splits"][sp]
            groups = [g for g in ("seen", "unseen") if any(rows[m][g]["episodes"] for m in rows)] or ["all"]
            x = np.arange(len(groups))
            w = 0.8 / max(len(rows), 1)
            for i, (m, r) in enumerate(rows.items()):
                rate = [100 * (r[g]["rate"] or 0) for g in groups]
                err = [[100 * ((r[g]["rate"] or 0) - r[g]["ci"][0]) for g in groups], [100 * (r[g]["ci"][1] - (r[g]["rate"] or 0)) for g in groups]]
                bars = ax.bar(x + (i - (len(rows) - 1) / 2) * w, rate, w, yerr=err, capsize=3, label=m, color=colors.get(m),
                              edgecolor="k", linewidth=0.6)
                # the value on every bar: a 0% bar has no height, its label and outline still show it
                ax.bar_label(bars, labels=[f"{v:.0f}%" for v in rate], padding=2, fontsize=7)
                ax.plot(x + (i - (len(rows) - 1) / 2) * w, rate, "_", color=colors.get(m), markersize=14, mew=2.5)
            ax.set_xticks(x, groups)
            ax.set_ylim(0, 110)
            ax.set_title(sp)
            ax.set_ylabel("success rate (%)")
        axes[0][0].legend(loc="upper left", fontsize=8, ncol=len(s["splits"][splits[0]]))
        fig.suptitle("Success rate, pooled over training seeds, 95% Wilson intervals", fontsize=10)
        made.append(save_figure(fig, lay.figure("success_rates")))
    # paired differences: a forest plot, one row per split / group / comparison
    # (a split with seen/unseen groups shows those; one without, e.g. single, shows "all")
    rows = []
    for sp, pds in s.get("paired", {}).items():
        ds = [d for d in pds.values() if d["diff"] is not None]
        rows += [(f"{sp} {d['group']}: {d['a']} - {d['b']}", d) for d in ([d for d in ds if d["group"] != "all"] or ds)]
    if rows:
        fig, ax = plt.subplots(figsize=(7, 0.32 * len(rows) + 1.2))
        y = np.arange(len(rows))[::-1]
        for yi, (_, d) in zip(y, rows):
            col = "#dd8452" if d["a"] == "skillmemo" and d["b"] == "egts" else ("#4c72b0" if d["b"] == "dp" else "#8c8c8c")
            ax.plot([100 * d["ci"][0], 100 * d["ci"][1]], [yi, yi], "-", color=col)
            ax.plot([100 * d["diff"]], [yi], "o", color=col)
        ax.axvline(0, c="k", lw=0.8)
        ax.set_yticks(y, [r[0] for r in rows], fontsize=7)
        ax.set_xlabel("success-rate difference A - B (points), paired 95% interval")
        made.append(save_figure(fig, lay.figure("paired_differences")))
    # gate trace
    tr = lay.load_gate_trace()
    if tr:
        methods = [m for m in ("egts", "skillmemo") if m in tr]
        fig, axes = plt.subplots(len(methods), 1, figsize=(8, 2.4 * len(methods)), squeeze=False, sharex=True)
        for ax, m in zip(axes[:, 0], methods):
            g = np.array([t["gates"] for t in tr[m]["trace"]], dtype=float)  # (T, N)
            if g.size:
                ax.stackplot(np.arange(g.shape[0]), g.T, labels=[f"expert {i}" for i in range(g.shape[1])])
            used = [k for k, t in enumerate(tr[m]["trace"]) if t["memory_used"]]
            if used:  # a strip above the gates: the control steps whose gate memory fused
                ax.plot(used, [1.05] * len(used), "k|", markersize=7)
                ax.text(1.0, 1.05, "  memory fused", transform=ax.get_yaxis_transform(), va="center", fontsize=7)
            n_steps = len(tr[m]["trace"])
            mem_note = (f"memory fused at {len(used)} of {n_steps} steps (strip above)" if used else
                        "memory off" if m == "egts" else f"memory fused at none of {n_steps} steps")
            ax.set_ylim(0, 1.1)
            ax.set_ylabel("gate weight")
            ax.set_title(f"{m}: {tr['task']} ({'success' if tr[m]['success'] else 'failure'}); {mem_note}", fontsize=9)
        axes[-1, 0].set_xlabel("control step")
        axes[0, 0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # beside the plot, not over it
        made.append(save_figure(fig, lay.figure("gate_weights")))
    # expert ablation
    abl = s.get("ablation_experts") or {}
    if abl:
        ns = sorted(abl, key=int)
        fig, ax = plt.subplots(figsize=(5, 3.4))
        r = [100 * (abl[n]["all"]["rate"] or 0) for n in ns]
        lo = [100 * abl[n]["all"]["ci"][0] for n in ns]
        hi = [100 * abl[n]["all"]["ci"][1] for n in ns]
        ax.errorbar([int(n) for n in ns], r, yerr=[np.subtract(r, lo), np.subtract(hi, r)], fmt="o-", capsize=3)
        ax.set_xlabel("experts N")
        ax.set_ylabel("success rate (%)")
        ax2 = ax.twinx()
        ax2.plot([int(n) for n in ns], [abl[n]["chunk_p50_ms"] or 0 for n in ns], "s--", color="#dd8452")
        ax2.set_ylabel("chunk inference p50 (ms)", color="#dd8452")
        made.append(save_figure(fig, lay.figure("ablation_experts")))
    # fleet: one time axis (s since the fleet started) for every panel
    f = lay.load_fleet()
    if f and f.samples:
        made.append(_fleet_plot(f, lay.figure("fleet")))
    return made


def _fleet_plot(f: FleetRun, path: Path) -> Path:
    """Bank size, prunes, reliable fraction and success over one time axis (s since the fleet
    started); counts from 0 and fractions on 0-100%, so flat or zero series read as such, and
    no reliable fraction before the first retrieval."""
    import matplotlib.pyplot as plt
    import numpy as np

    sm = f.samples
    t = np.array([x["t"] for x in sm], float)
    eps = f.episodes
    t0 = f.t0 if f.t0 is not None else (eps[0].t_end - sm[0]["t"] if eps else 0.0)  # older results: no t0
    t_ep = np.array([e.t_end - t0 for e in eps], float)
    t_max = max([t.max() if t.size else 0.0] + ([t_ep.max()] if t_ep.size else [])) or 1.0
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.5), sharex=True)
    ent = [x["entries"] for x in sm]
    axes[0, 0].plot(t, ent)
    axes[0, 0].axhline(f.capacity, ls=":", c="k", label=f"capacity {f.capacity}")
    axes[0, 0].set_ylim(0, 1.1 * max([f.capacity, *ent]))
    axes[0, 0].legend(fontsize=7, loc="lower right")
    axes[0, 0].set_title("bank size (entries)")
    top = 0
    for reason in ("age", "unused", "failure", "keep"):
        ys = [x["prunes"].get(reason, 0) for x in sm]
        top = max(top, *ys)
        axes[0, 1].plot(t, ys, label=reason)
    axes[0, 1].set_ylim(0, max(top, 1) * 1.15)  # all zero: a flat line at 0 on 0-1, not +-0.04
    axes[0, 1].yaxis.get_major_locator().set_params(integer=True)
    axes[0, 1].set_title("prunes by reason (cumulative)" + ("" if top else ": none"))
    axes[0, 1].legend(fontsize=7, ncol=4, loc="upper left")
    # None until the bank has answered a retrieval: not plotted (a gap), never 0
    rf = np.array([np.nan if x["reliable_fraction"] is None or not x.get("retrievals") else 100 * x["reliable_fraction"]
                   for x in sm], float)
    axes[1, 0].plot(t, rf, ".-", ms=3)
    axes[1, 0].set_ylim(0, 105)
    first = next((x["t"] for x in sm if x.get("retrievals")), None)
    if first is not None and first > t[0]:
        axes[1, 0].axvspan(0, first, color="0.9", label="no retrieval yet")
        axes[1, 0].legend(fontsize=7, loc="lower right")
    axes[1, 0].set_title("reliable share of retrievals so far (%)")
    if eps:
        k = max(1, len(eps) // 10)
        succ = np.convolve([float(e.success) for e in eps], np.ones(k) / k, mode="valid")
        axes[1, 1].plot(t_ep[k - 1:], 100 * succ, "o-", ms=3, label=f"success (rolling {k})" if k > 1 else "success")
        ax2 = axes[1, 1].twinx()
        lat = np.array([np.nan if e.latency_ms_p50 is None else e.latency_ms_p50 for e in eps], float)
        ax2.plot(t_ep, lat, ".", color="#dd8452", ms=4)
        ax2.set_ylim(0, 1.2 * np.nanmax(lat) if np.isfinite(lat).any() else 1.0)
        ax2.set_ylabel("robot retrieval p50 (ms)", color="#dd8452")
    axes[1, 1].set_ylim(-3, 105)
    axes[1, 1].set_title(f"episode success (%), at each episode's end; {sum(e.success for e in eps)} of {len(eps)}")
    for ax in axes.flat:
        ax.set_xlim(0, t_max * 1.02)
    for ax in axes[1]:
        ax.set_xlabel("s since the fleet started")
    return save_figure(fig, path)


# ---------------------------------------------------------------------------- markdown
def _split_details(s: dict, split: str) -> list[str]:
    """The paired differences and the memory-use table of one split."""
    L: list[str] = []
    pds = s.get("paired", {}).get(split) or {}
    if pds:
        L += ["", f"### {split}: paired differences (matched task, layout seed and training seed)", "",
              "| A - B | group | difference | 95% CI | A only / B only | McNemar p | per-seed |", "|---|---|---:|---|---|---:|---|"]
        for d in pds.values():
            L.append(f"| {d['a']} - {d['b']} | {d['group']} | {100 * d['diff']:+.1f} | [{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}] | "
                     f"{d['a_only']} / {d['b_only']} | {d['p_mcnemar']:.3f} | {', '.join(f'{100 * x:+.0f}' for x in d['per_seed'])} |")
    mu = s.get("memory_use", {}).get(split) or {}
    rows = {k: v for k, v in mu.items() if k.startswith("skillmemo/")}
    if rows:
        L += ["", f"### {split}: memory during the test episodes (skillmemo, every chunk)", "",
              "| group | chunks | ok (reliable) | unreliable | late | other | gate changed | mean similarity | chunk p50 (egts) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
        for k, v in rows.items():
            g = k.split("/", 1)[1]
            st, n = v["status"], v["chunks"]
            other = n - st.get("ok", 0) - st.get("unreliable", 0) - st.get("late", 0)
            eg = mu.get(f"egts/{g}", {}).get("chunk_ms_p50")
            sim = f"{v['mean_similarity']:.3f}" if v["mean_similarity"] is not None else "-"
            ms = f"{v['chunk_ms_p50']:.1f} ms" if v["chunk_ms_p50"] is not None else "-"
            L.append(f"| {g} | {n} | {100 * st.get('ok', 0) / n:.1f}% | {100 * st.get('unreliable', 0) / n:.1f}% | "
                     f"{100 * st.get('late', 0) / n:.1f}% | {100 * other / n:.1f}% | {100 * v['used_fraction']:.1f}% | {sim} | "
                     f"{ms} ({f'{eg:.1f} ms' if eg is not None else '-'}) |")
    return L


SMOKE_BANNER = (
    "> **This is a smoke run: a plumbing check, not a result.** Each model trains {steps} steps on {demos} demos per "
    "task and is tested on {eps} episodes per task, so a success rate of 0% for every method is expected and no "
    "difference below is a finding. What it checks: demos, training, a real `skillmemo-memd`, evaluation with and "
    "without memory, the fleet and this report all run end to end. A working policy is the default preset, "
    "`skillmemo-study --out runs/quick` (about 10 minutes on 2 cores); the full grid is `skillmemo-study --preset "
    "paper --out runs/paper` (3 training seeds, 40 test episodes per task and seed; hours on 2 cores, resumable); "
    "its results are in EXPERIMENTS.md.")


QUICK_BANNER = (
    "> **A small-scale run of the converged recipe: a working policy in minutes, not the verdict.** One training seed, "
    "{demos} demos per task, {steps} steps of a half-width model, {eps} test episodes per task, so each rate below is "
    "about +-20 points wide and a memory on/off difference this small is noise. The verdict, 3 training seeds and "
    "240+ paired episodes per comparison, is in EXPERIMENTS.md; `skillmemo-study --preset paper` is the full grid.")


def _pct0(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _counts(d: dict | None) -> str:
    """{'ok': 85, 'late': 5} -> "ok 85, late 5" (largest first)."""
    return ", ".join(f"{k} {v}" for k, v in sorted((d or {}).items(), key=lambda kv: -kv[1])) or "none"


def _ms(x: float | None) -> str:
    return "-" if x is None else (f"{x:.1f} ms" if x < 100 else f"{x:.0f} ms")


def to_markdown(s: dict, cfg, figs: list[Path]) -> str:
    L = [f"# SkillMemo vs Diffusion Policy: preset `{cfg.preset}`", ""]
    if cfg.preset == "smoke":
        L += [SMOKE_BANNER.format(steps=cfg.train_steps, demos=cfg.demos_per_task, eps=cfg.eval_episodes), ""]
    elif cfg.preset == "quick":
        L += [QUICK_BANNER.format(steps=cfg.train_steps, demos=cfg.demos_per_task, eps=cfg.eval_episodes), ""]
    L.append(f"Training seeds {list(cfg.seeds)}; {cfg.demos_per_task} demos per training task; {cfg.train_steps} steps of batch "
             f"{cfg.batch_size}; {cfg.eval_episodes} test episodes per task per seed (held-out test seed range). "
             f"Rates pool all seeds; brackets are 95% Wilson intervals; per-seed rates follow.")
    if s.get("wall_seconds"):
        L.append(f"Wall time of the run: {s['wall_seconds'] / 60:.1f} min (1-minute load average up to {s['load']:.1f} "
                 f"at the end of a run, on {s['cpus']} CPUs)." if s.get("load") is not None else
                 f"Wall time of the run: {s['wall_seconds'] / 60:.1f} min.")
    ch = s.get("fusion_choice")
    if ch:
        L += ["", f"lambda = {ch['lam']}, delta = {ch['delta']}: chosen on the validation seeds of {ch['split']} "
                  f"(training seed {ch['seed']}), never on test seeds."]
    for split, rows in s["splits"].items():
        if not rows:
            continue
        L += ["", f"## {split}", "", "| method | seen | unseen | all | per-seed (all) | memory fused (of chunks) |",
              "|---|---|---|---|---|---|"]
        for m, r in rows.items():
            L.append(f"| {m} | {_pct(r['seen'])} | {_pct(r['unseen'])} | {_pct(r['all'])} | "
                     f"{', '.join(f'{100 * x:.0f}%' for x in r['all']['per_seed'])} | {fused_note(r.get('fused'))} |")
        low = [m for m, r in rows.items() if (r.get("fused") or {}).get("low")]
        if low:
            L += ["", f"Memory was fused in fewer than {100 * LOW_FUSED_SHARE:.0f}% of the chunks of {', '.join(low)} (late "
                      f"answers, errors or unreliable retrievals): those rates are mostly the policy's own and are not a "
                      f"measurement of memory."]
        tasks = s["per_task"][split]
        methods = list(rows)
        L += ["", "| task | group | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
        for t, d in tasks.items():
            L.append(f"| {t} | {d['group']} | " + " | ".join(
                f"{100 * d[m]['rate']:.0f}% [{100 * d[m]['ci'][0]:.0f}, {100 * d[m]['ci'][1]:.0f}]" if m in d else "-" for m in methods) + " |")
        L += _split_details(s, split)
    pre = s.get("prechecks") or {}
    if pre:
        def ci(x, p=3):
            return "-" if x is None else f"{x['mean']:.{p}f} [{x['lo']:.{p}f}, {x['hi']:.{p}f}]"

        L += ["", "## Pre-checks P0-P3 (offline, before any test rollout; policy_client/diagnostics.py)", "",
              "Each trained checkpoint on held-out training demos (seen tasks) and on expert demos of the unseen pairs "
              "(train-range seeds it never trained on). P0: open-loop action error (normalised units). P1: I(top-1 "
              "expert; task) in bits, of H(task). P2: chunk distance under a gate swap and under memory fusion, over a "
              "second noise draw (dp has no gate: its P1-P3 are zero by construction; its P0 is the baseline). P3: open-loop error with memory minus without, paired per episode (negative = memory "
              "helps; it passes when the whole interval is below zero). Brackets: 95% bootstrap intervals over episodes.", "",
              "| checkpoint | P0 held | P0 unseen | P1 held (of H) | P1 unseen (of H) | P2 swap / noise | P2 memory / noise | "
              "P3 held | P3 unseen | P3 passes |", "|---|---|---|---|---|---:|---:|---|---|---|"]
        for name, r in pre.items():
            p1 = [("-" if x is None else f"{ci(x)} ({x['h']:.2f})") for x in (r["p1_held"], r["p1_unseen"])]
            passes = "-" if r["p3_unseen_passes"] is None else ("yes" if r["p3_unseen_passes"] else "no")
            L.append(f"| {name} | {ci(r['p0_held'])} | {ci(r['p0_unseen'])} | {p1[0]} | {p1[1]} | {r['p2_swap_over_noise']:.2f} | "
                     f"{r['p2_memory_over_noise']:.2f} | {ci(r['p3_held'], 4)} | {ci(r['p3_unseen'], 4)} | {passes} |")
    diag = s.get("diagnostics") or {}
    if diag:
        def fmt(x, p=3):
            return "-" if x is None else f"{x:.{p}f}"
        L += ["", "## Does the gate matter? (EGTS checkpoints, held-out 20% of the demos; policy_client/analysis.py)", "",
              "Routing: I(top-1 expert; task) against H(task), and I(top-1 expert; episode progress, 5 bins). Action distance: "
              "mean L2 over the chunk in normalised action units, at a fixed initial noise, when only the combine weights change "
              "(another task's weights: swap; one expert: expert; the real fused gate at the chosen lambda/delta: memory), "
              "against another noise draw with the policy's own weights (noise). Means over training seeds.", "",
              "| split | I(top1; task) / H(task) bits | I(top1; progress) bits | mean top-1 gate | d noise | d swap | d one expert | "
              "d memory | weight L1 memory (swap) | reliable |", "|---|---|---:|---:|---:|---:|---:|---:|---|---:|"]
        for split, d in diag.items():
            L.append(f"| {split} | {fmt(d['mi_top1_task_bits'])} / {fmt(d['task_entropy_bits'], 2)} | {fmt(d['mi_top1_progress_bits'])} | "
                     f"{fmt(d['mean_top1_prob'], 2)} | {fmt(d['d_noise'])} | {fmt(d['d_swap'])} | {fmt(d['d_expert_mean'])} | "
                     f"{fmt(d['d_memory'])} | {fmt(d['weight_l1_memory'], 2)} ({fmt(d['weight_l1_swap'], 2)}) | "
                     f"{fmt(d['reliable_fraction'], 2)} |")
    if ch and ch.get("grid"):
        L += ["", "## lambda and delta (validation seeds)", "", "| lambda | delta | success | 95% CI | episodes |", "|---:|---:|---:|---|---:|"]
        for r in ch["grid"]:
            L.append(f"| {r['lam']} | {r['delta']} | {100 * r['rate']:.1f}% | [{100 * r['ci_low']:.0f}, {100 * r['ci_high']:.0f}] | {r['episodes']} |")
    abl = s.get("ablation_experts") or {}
    if abl:
        L += ["", f"## Number of experts ({cfg.ablation_split}, memory on for N > 1)", "",
              "| N | all | unseen | chunk inference p50 |", "|---:|---|---|---:|"]
        for n in sorted(abl, key=int):
            a = abl[n]
            L.append(f"| {n} | {_pct(a['all'])} | {_pct(a['unseen'])} | {a['chunk_p50_ms']:.1f} ms |" if a["chunk_p50_ms"] else
                     f"| {n} | {_pct(a['all'])} | {_pct(a['unseen'])} | - |")
    f = s.get("fleet")
    if f:
        pr = f["prunes"] or {}
        L += ["", "## Lifelong fleet", "",
              f"{f['robots']} robot processes, {f['episodes']} episodes, one bank of capacity {f['capacity']}: "
              f"{f['inserted']} segments inserted, {f['final_entries']} entries at the end, pruned "
              f"{sum(pr.values())} ({_counts({k: v for k, v in pr.items() if v})}), "
              f"{_pct0(f['reliable_fraction'])} of retrievals reliable; chunks by memory status: {_counts(f['status_counts'])}; "
              f"median robot-side retrieval p50 {_ms(f['robot_latency_ms_p50_median'])}.",
              f"Success in the first half {_pct(f['first_half'])}, second half {_pct(f['second_half'])}."]
        if f.get("windows"):
            L += ["", "| episodes (in finishing order) | success | inserted | bank entries after | prunes after (age/unused/failure) | "
                      "reliable fraction | late chunks | robot retrieval p50 |", "|---|---|---:|---:|---|---:|---:|---:|"]
            for w in f["windows"]:
                pr = w["prunes"] or {}
                rf = f"{100 * w['reliable_fraction']:.0f}%" if w["reliable_fraction"] is not None else "-"
                lat = f"{w['robot_latency_ms_p50']:.1f} ms" if w["robot_latency_ms_p50"] is not None else "-"
                L.append(f"| {w['episodes'][0]}-{w['episodes'][1] - 1} | {_pct(w['success'])} | {w['inserted']} | {w['entries']} | "
                         f"{pr.get('age', 0)}/{pr.get('unused', 0)}/{pr.get('failure', 0)} | {rf} | {w['late']} of {w['chunks']} | {lat} |")
    L += ["", "## What the data supports", ""] + [f"- {c}" for c in s["claims"]]
    if figs:
        L += [""] + [f"![{p.stem}]({p.name})" for p in figs]
    return "\n".join(L) + "\n"


def write_report(res: "Path | ResultLayout", cfg) -> Path:
    lay = _layout(res)
    s = summarise(lay, cfg)
    figs = plots(lay, s)
    lay.summary.write_text(json.dumps(s, indent=2))
    lay.report.write_text(to_markdown(s, cfg, figs))
    return lay.report
