"""What the studies share (the product's and the research's): atomic JSON result files, chunk-start
windows of episodes, and the fleet run's summary.  Public, so no study reaches into another's
private names; it imports no study (the research studies' own data is in ``research/fewshot.py``).

    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from skillmemo.study.common import write_json
    >>> p = Path(tempfile.mkdtemp()) / "r" / "x.json"
    >>> write_json(p, {"a": 1}); json.loads(p.read_text())
    {'a': 1}
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from skillmemo.protocol.config import config_from_args

from .layout import FleetRun
from .stats import wilson_interval


def parse_study(parser, config_cls, argv):
    """A study's ``main`` prologue: parse ``argv`` with its ``parser`` into ``(args, cfg)`` of its one
    config dataclass, and log at INFO.  A bad value prints ``PROG: error: ...`` (naming the field and
    the value) to stderr and gives ``cfg = None``, for the study to exit 2 having written nothing.

    Example (in a study's ``main``)::

        args, cfg = parse_study(build_parser(), SelfFillConfig, argv)
        if cfg is None:
            return 2
    """
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args, config_from_args(config_cls, args)
    except ValueError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return args, None


def save_figure(fig, path: Path) -> Path:
    """Lay out, write (110 dpi, the parent folder made if missing) and close a matplotlib figure: the
    one ending of every study's plot."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_json(path: Path, obj: dict) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (a temp file, then a rename): a reader or a resumed
    run never sees half a result file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def chunk_windows(policy, episodes) -> tuple[np.ndarray, np.ndarray]:
    """Observation windows (C, To, D_obs) and tokens (C, K) at the chunk starts t = 0, Ta, ... of ``episodes``."""
    from skillmemo.policy_client.dataset import window_indices

    cfg = policy.cfg
    obs, tok = [], []
    for e in episodes:
        starts = np.arange(0, len(e), cfg.action_steps)
        o_idx, _ = window_indices(len(e), starts, cfg.obs_steps, 1)
        obs.append(np.asarray(e.obs, np.float32)[o_idx])  # (c, To, D_obs)
        tok.append(np.repeat(np.asarray(e.task_tokens, np.int64)[None], len(starts), 0))  # (c, K)
    return np.concatenate(obs), np.concatenate(tok)


def status_sum(records) -> dict[str, int]:
    """Sum the per-record ``status`` count dicts (memory-use dicts or fleet episodes)."""
    total: Counter = Counter()
    for r in records:
        total.update(r["status"] if isinstance(r, dict) else r.status)
    return dict(total)


def fleet_summary(f: FleetRun | None) -> dict | None:
    """A fleet run's summary: success in the first and second half, per-quarter windows (status, reliable
    share, bank size and robot latency), prunes and inserts; None without a fleet run."""
    if not f:
        return None
    eps = f.episodes
    n = len(eps)
    half = n // 2
    first = [e.success for e in eps[:half]]
    second = [e.success for e in eps[half:]]
    lat = [e.latency_ms_p50 for e in eps if e.latency_ms_p50 is not None]
    status = status_sum(eps)

    def rate(xs):
        s, m = sum(xs), len(xs)
        lo, hi = wilson_interval(s, m) if m else (0, 0)
        return {"successes": s, "episodes": m, "rate": s / m if m else None, "ci": [lo, hi]}

    windows = []
    t0 = f.t0  # absolute start of the monitor's sample clock (None in older results)
    k = max(1, -(-n // 4))
    for i in range(0, n, k):
        w = eps[i:i + k]
        st = status_sum(w)
        answered = st.get("ok", 0) + st.get("unreliable", 0)
        smp = [x for x in f.samples if x["t"] <= w[-1].t_end - t0] if t0 is not None else []
        last = smp[-1] if smp else None
        wl = sorted(e.latency_ms_p50 for e in w if e.latency_ms_p50 is not None)
        windows.append({"episodes": [i, i + len(w)], "success": rate([e.success for e in w]),
                        "inserted": sum(e.inserted for e in w), "entries": last["entries"] if last else None,
                        "prunes": last["prunes"] if last else None,
                        "reliable_fraction": st.get("ok", 0) / answered if answered else None,
                        "late": st.get("late", 0), "chunks": sum(st.values()),
                        "robot_latency_ms_p50": wl[len(wl) // 2] if wl else None})
    return {"episodes": n, "robots": f.robots, "capacity": f.capacity, "final_entries": f.final["entries"], "windows": windows,
            "prunes": f.final["prunes"], "inserted": sum(e.inserted for e in eps),
            "reliable_fraction": f.final["reliable_fraction"], "first_half": rate(first), "second_half": rate(second),
            "status_counts": status, "robot_latency_ms_p50_median": float(sorted(lat)[len(lat) // 2]) if lat else None}
