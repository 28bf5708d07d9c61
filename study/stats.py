"""The study's statistics: binomial intervals and paired differences of success rates.

``wilson_interval`` is defined with the evaluation harness (``skillmemo.sim_bridge.evaluate``),
which reports every rate with its interval and sits below the study; it is re-exported here so
the study has one statistics module.
"""

from __future__ import annotations

import math
from typing import Any

from skillmemo.sim_bridge.evaluate import wilson_interval

__all__ = ["paired_difference", "paired_text", "wilson_interval"]


def paired_difference(pairs: "list[tuple[bool, bool]]", z: float = 1.959963984540054) -> dict[str, Any]:
    """Success-rate difference A - B over matched episodes (same task, layout seed and training
    seed), with Newcombe's score interval for paired proportions (1998, method 10) and the exact
    two-sided McNemar p-value on the discordant pairs.

    Matching removes the layout-to-layout variance that two separate Wilson intervals carry, so
    it resolves smaller differences than "the intervals do not overlap".
    """
    n = len(pairs)
    if n == 0:
        return {"n": 0, "diff": None, "ci": [None, None], "a_only": 0, "b_only": 0, "p_mcnemar": None}
    a = sum(1 for x, y in pairs if x and y)
    b = sum(1 for x, y in pairs if x and not y)
    c = sum(1 for x, y in pairs if y and not x)
    d = n - a - b - c
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    den = math.sqrt((a + b) * (c + d) * (a + c) * (b + d))
    num = a * d - b * c
    phi = 0.0 if den == 0 else (max(num - n / 2, 0.0) if num > 0 else num) / den
    diff = p1 - p2
    dl = math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    du = math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    k, m = min(b, c), b + c
    p = 1.0 if m == 0 else min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2**m)
    return {"n": n, "diff": diff, "ci": [max(-1.0, diff - dl), min(1.0, diff + du)], "a_only": b, "b_only": c,
            "p_mcnemar": p}


def paired_text(d: dict | None) -> str:
    """One :func:`paired_difference` as table text, in points: ``+8.0 [+0.5, +15.3], p 0.048, n 200``
    (``-`` for none).

    >>> paired_text(paired_difference([(True, False)] * 3 + [(True, True)] * 7))
    '+30.0 [-3.8, +60.3], p 0.250, n 10'
    """
    if not d or d.get("diff") is None:
        return "-"
    return f"{100 * d['diff']:+.1f} [{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}], p {d['p_mcnemar']:.3f}, n {d['n']}"
