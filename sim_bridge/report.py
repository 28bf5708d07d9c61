"""The study's report: tables with 95% intervals, plots, and which claims the data supports.

Reads the result files an :class:`~.experiment.Experiment` wrote and produces, in the same
folder, ``report.md``, ``summary.json`` and PNG figures.  Rates are pooled over training seeds
(successes / episodes) with a Wilson interval; per-seed rates are listed beside them.  A
difference between two methods is called *supported* only when their 95% intervals do not
overlap; otherwise the report says the data does not resolve it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .evaluate import wilson_interval

GROUPS = ("seen", "unseen", "all")


def _load(p: Path) -> dict | None:
    return json.loads(p.read_text()) if p.exists() else None


def pooled(reports: list[dict], group: str) -> dict:
    s = sum(r["summary"][group]["successes"] for r in reports if group in r["summary"])
    n = sum(r["summary"][group]["episodes"] for r in reports if group in r["summary"])
    lo, hi = wilson_interval(s, n) if n else (0.0, 0.0)
    return {"successes": s, "episodes": n, "rate": s / n if n else None, "ci": [lo, hi],
            "per_seed": [r["summary"][group]["rate"] for r in reports if group in r["summary"]]}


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


def summarise(res: Path, cfg) -> dict:
    out: dict[str, Any] = {"splits": {}, "per_task": {}}
    for split in cfg.splits:
        rows: dict[str, dict] = {}
        tasks: dict[str, dict] = {}
        for method in ("dp", "egts", "skillmemo"):
            reps = [r for r in (_load(res / "eval" / split / f"{method}-s{s}.json") for s in cfg.seeds) if r]
            if not reps:
                continue
            rows[method] = {g: pooled(reps, g) for g in GROUPS}
            per: dict[str, list] = {}
            for r in reps:
                for t in r["tasks"]:
                    per.setdefault(t["task"], [0, 0, t["group"]])
                    per[t["task"]][0] += t["successes"]
                    per[t["task"]][1] += t["episodes"]
            for t, (s, n, g) in per.items():
                lo, hi = wilson_interval(s, n)
                tasks.setdefault(t, {"group": g})[method] = {"successes": s, "episodes": n, "rate": s / n, "ci": [lo, hi]}
        out["splits"][split] = rows
        out["per_task"][split] = tasks
    choice = _load(res / "sweep" / "choice.json")
    out["fusion_choice"] = choice
    abl = {}
    for n in cfg.expert_counts:
        reps = [r for r in (_load(res / "ablation_experts" / f"N{n}-s{s}.json") for s in cfg.seeds) if r]
        lat = _load(res / "ablation_experts" / f"N{n}-latency.json")
        if reps:
            abl[str(n)] = {**{g: pooled(reps, g) for g in GROUPS}, "chunk_p50_ms": lat["chunk_p50_ms"] if lat else None}
    out["ablation_experts"] = abl
    out["fleet"] = _fleet_summary(_load(res / "fleet" / "fleet.json"))
    cfgj = _load(res / "config.json")
    out["wall_seconds"] = cfgj["wall_seconds"] if cfgj else None
    out["claims"] = _claims(out)
    return out


def _fleet_summary(f: dict | None) -> dict | None:
    if not f:
        return None
    eps = f["episodes"]
    n = len(eps)
    half = n // 2
    first = [e["success"] for e in eps[:half]]
    second = [e["success"] for e in eps[half:]]
    lat = [e["latency_ms_p50"] for e in eps if e["latency_ms_p50"] is not None]
    status: dict[str, int] = {}
    for e in eps:
        for k, v in e["status"].items():
            status[k] = status.get(k, 0) + v

    def rate(xs):
        s, m = sum(xs), len(xs)
        lo, hi = wilson_interval(s, m) if m else (0, 0)
        return {"successes": s, "episodes": m, "rate": s / m if m else None, "ci": [lo, hi]}

    return {"episodes": n, "robots": f["robots"], "capacity": f["capacity"], "final_entries": f["final"]["entries"],
            "prunes": f["final"]["prunes"], "inserted": sum(e["inserted"] for e in eps),
            "reliable_fraction": f["final"]["reliable_fraction"], "first_half": rate(first), "second_half": rate(second),
            "status_counts": status, "robot_latency_ms_p50_median": float(sorted(lat)[len(lat) // 2]) if lat else None}


def _claims(s: dict) -> list[str]:
    out = []
    for split, rows in s["splits"].items():
        for g in ("unseen", "seen", "all"):
            if "skillmemo" not in rows or rows["skillmemo"][g]["rate"] is None:
                continue
            for base in ("dp", "egts"):
                if base not in rows or rows[base][g]["rate"] is None:
                    continue
                c = compare(rows["skillmemo"][g], rows[base][g])
                a, b = rows["skillmemo"][g], rows[base][g]
                if c == "unresolved":
                    out.append(f"{split}/{g}: SkillMemo {100 * a['rate']:.1f}% vs {base} {100 * b['rate']:.1f}%: "
                               f"the 95% intervals overlap, so this data does not show a difference.")
                else:
                    out.append(f"{split}/{g}: SkillMemo is {c} than {base} ({100 * a['rate']:.1f}% vs {100 * b['rate']:.1f}%, "
                               f"intervals do not overlap).")
    return out


# ---------------------------------------------------------------------------- plots
def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plots(res: Path, s: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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
                ax.bar(x + (i - (len(rows) - 1) / 2) * w, rate, w, yerr=err, capsize=3, label=m, color=colors.get(m))
            ax.set_xticks(x, groups)
            ax.set_ylim(0, 105)
            ax.set_title(sp)
            ax.set_ylabel("success rate (%)")
        axes[0][0].legend(loc="lower left", fontsize=8)
        fig.suptitle("Success rate, pooled over training seeds, 95% Wilson intervals", fontsize=10)
        made.append(_save(fig, res / "success_rates.png"))
    # gate trace
    tr = _load(res / "gates" / "trace.json")
    if tr:
        methods = [m for m in ("egts", "skillmemo") if m in tr]
        fig, axes = plt.subplots(len(methods), 1, figsize=(8, 2.4 * len(methods)), squeeze=False, sharex=True)
        for ax, m in zip(axes[:, 0], methods):
            g = np.array([t["gates"] for t in tr[m]["trace"]], dtype=float)  # (T, N)
            if g.size:
                ax.stackplot(np.arange(g.shape[0]), g.T, labels=[f"expert {i}" for i in range(g.shape[1])])
            used = [k for k, t in enumerate(tr[m]["trace"]) if t["memory_used"]]
            if used:
                ax.plot(used, [1.02] * len(used), "k|", markersize=6, label="memory fused")
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("gate weight")
            ax.set_title(f"{m}: {tr['task']} ({'success' if tr[m]['success'] else 'failure'})", fontsize=9)
        axes[-1, 0].set_xlabel("control step")
        axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
        made.append(_save(fig, res / "gate_weights.png"))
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
        made.append(_save(fig, res / "ablation_experts.png"))
    # fleet
    f = _load(res / "fleet" / "fleet.json")
    if f and f["samples"]:
        sm = f["samples"]
        t = [x["t"] for x in sm]
        fig, axes = plt.subplots(2, 2, figsize=(9, 5.5))
        axes[0, 0].plot(t, [x["entries"] for x in sm])
        axes[0, 0].axhline(f["capacity"], ls=":", c="k")
        axes[0, 0].set_title("bank size (entries)")
        for reason in ("age", "unused", "failure", "keep"):
            axes[0, 1].plot(t, [x["prunes"][reason] for x in sm], label=reason)
        axes[0, 1].set_title("prunes by reason (cumulative)")
        axes[0, 1].legend(fontsize=7)
        axes[1, 0].plot(t, [x["reliable_fraction"] or 0 for x in sm])
        axes[1, 0].set_title("reliable fraction of retrievals")
        eps = f["episodes"]
        t0 = eps[0]["t_end"] if eps else 0
        k = max(1, len(eps) // 10)
        succ = np.convolve([float(e["success"]) for e in eps], np.ones(k) / k, mode="valid") if eps else []
        axes[1, 1].plot([e["t_end"] - t0 for e in eps][k - 1:], 100 * np.asarray(succ), label=f"success (rolling {k})")
        lat = [e["latency_ms_p50"] for e in eps]
        ax2 = axes[1, 1].twinx()
        ax2.plot([e["t_end"] - t0 for e in eps], [x if x is not None else np.nan for x in lat], ".", color="#dd8452", ms=3)
        ax2.set_ylabel("robot retrieval p50 (ms)", color="#dd8452")
        axes[1, 1].set_title("fleet success rate (%)")
        for ax in axes.flat:
            ax.set_xlabel("s")
        made.append(_save(fig, res / "fleet.png"))
    return made


# ---------------------------------------------------------------------------- markdown
def to_markdown(s: dict, cfg, figs: list[Path]) -> str:
    L = [f"# SkillMemo vs Diffusion Policy: preset `{cfg.preset}`", ""]
    L.append(f"Training seeds {list(cfg.seeds)}; {cfg.demos_per_task} demos per training task; {cfg.train_steps} steps of batch "
             f"{cfg.batch_size}; {cfg.eval_episodes} test episodes per task per seed (held-out test seed range). "
             f"Rates pool all seeds; brackets are 95% Wilson intervals; per-seed rates follow.")
    if s.get("wall_seconds"):
        L.append(f"Wall time of the run: {s['wall_seconds'] / 60:.1f} min.")
    ch = s.get("fusion_choice")
    if ch:
        L += ["", f"lambda = {ch['lam']}, delta = {ch['delta']}: chosen on the validation seeds of {ch['split']} "
                  f"(training seed {ch['seed']}), never on test seeds."]
    for split, rows in s["splits"].items():
        if not rows:
            continue
        L += ["", f"## {split}", "", "| method | seen | unseen | all | per-seed (all) |", "|---|---|---|---|---|"]
        for m, r in rows.items():
            L.append(f"| {m} | {_pct(r['seen'])} | {_pct(r['unseen'])} | {_pct(r['all'])} | "
                     f"{', '.join(f'{100 * x:.0f}%' for x in r['all']['per_seed'])} |")
        tasks = s["per_task"][split]
        methods = list(rows)
        L += ["", "| task | group | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
        for t, d in tasks.items():
            L.append(f"| {t} | {d['group']} | " + " | ".join(
                f"{100 * d[m]['rate']:.0f}% [{100 * d[m]['ci'][0]:.0f}, {100 * d[m]['ci'][1]:.0f}]" if m in d else "-" for m in methods) + " |")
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
        L += ["", "## Lifelong fleet", "",
              f"{f['robots']} robot processes, {f['episodes']} episodes, one bank of capacity {f['capacity']}: "
              f"{f['inserted']} segments inserted, {f['final_entries']} entries at the end, prunes {f['prunes']}, "
              f"reliable fraction {f['reliable_fraction']}, memory status counts {f['status_counts']}, "
              f"median robot-side retrieval p50 {f['robot_latency_ms_p50_median']} ms.",
              f"Success in the first half {_pct(f['first_half'])}, second half {_pct(f['second_half'])}."]
    L += ["", "## What the data supports", ""] + [f"- {c}" for c in s["claims"]]
    if figs:
        L += [""] + [f"![{p.stem}]({p.name})" for p in figs]
    return "\n".join(L) + "\n"


def write_report(res: Path, cfg) -> Path:
    s = summarise(res, cfg)
    figs = plots(res, s)
    (res / "summary.json").write_text(json.dumps(s, indent=2))
    p = res / "report.md"
    p.write_text(to_markdown(s, cfg, figs))
    return p
