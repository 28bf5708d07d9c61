"""The chaos drills' one way to print their result and rewrite their section of RELIABILITY.md."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Callable


def add_report_args(p, default_report: Path, workdir_help: str = "where the drill's files go (default a temp dir)") -> None:
    """The flags every drill shares: ``--workdir``, ``--report`` (RELIABILITY.md), ``--no-report``."""
    p.add_argument("--workdir", default=None, help=workdir_help)
    p.add_argument("--report", default=str(default_report), help="the file whose section the drill rewrites")
    p.add_argument("--no-report", action="store_true", help="print the result only")


def write_report(path: Path, section: str, begin: str, end: str) -> None:
    """Replace the text between the ``begin`` and ``end`` markers of ``path`` with ``section``
    (which carries the markers itself); the markers are appended when the file has none."""
    text = path.read_text() if path.exists() else "# Reliability\n"
    if begin not in text:
        text += f"\n{begin}\n{end}\n"
    a, b = text.index(begin), text.index(end) + len(end) + 1
    path.write_text(text[:a] + section + text[b:])


def load_average() -> str:
    """The machine's load now, as the reports quote it next to their figures."""
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def command(script: str, argv: list[str] | None) -> str:
    """The command line that reproduces a drill, as the report shows it."""
    return (f"python bench/chaos/{script}" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))).strip()


def finish(res, report_section: Callable[[object, str], str], script: str, argv: list[str] | None, report: str,
           no_report: bool, begin: str, end: str, ok: bool) -> int:
    """Print ``res`` (a dataclass) and its report section, rewrite the report unless ``no_report``;
    the exit status is 0 when the drill met its bars (``ok``)."""
    print(json.dumps(asdict(res), indent=2))
    section = report_section(res, command(script, argv))
    print(section)
    if not no_report:
        write_report(Path(report), section, begin, end)
    return 0 if ok else 1
