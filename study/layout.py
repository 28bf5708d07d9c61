"""Where the study keeps everything, and the typed records it writes and reads back.

Two trees, each owned by one class, so no other code spells a path:

* :class:`WorkLayout` (``--out``): demonstrations, checkpoints, the memd data directory, fleet
  logs: large, regenerated, never committed.
* :class:`ResultLayout` (``--results``, default ``OUT/results``): the small result files (JSON,
  PNG, RRD) that go under ``results/`` in git::

      config.json                                  RunRecord: the config and the time of every invocation
      demos/<split>.json                           what collection kept
      train/<split>/<tag>-s<seed>.json             one trained model
      memory/<bank>.json                           one bank built from demos
      sweep/<split>-s<seed>-lam<l>-delta<d>.json   EvalReport on validation seeds
      sweep/choice.json                            FusionChoice: lambda and delta, and the grid
      eval/<split>/<method>-s<seed>.json           EvalReport on test seeds
      diagnostics/<split>-s<seed>.json             policy_client.analysis output (routing, sensitivity)
      prechecks/<split>/<method>-s<seed>.json      policy_client.diagnostics.precheck: P0-P3 with intervals (dp, egts)
      ablation_experts/N<n>-s<seed>.json           EvalReport;  N<n>-latency.json: ChunkLatency
      rrd/<method>.rrd, rrd/<method>.json          one recorded episode per method
      gates/trace.json                             gate weights over one episode
      fleet/fleet.json                             FleetRun
      report.md, summary.json, *.png               the report (study/report.py)

Every result file is written whole or not at all (:func:`write_json`), and a step whose file
exists is skipped, so an interrupted run resumes.  The report reads evaluations back through the
same type the evaluation wrote (:meth:`EvalReport.from_json`), and the fusion choice and fleet
run through the records below, never through re-spelled dict keys.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from skillmemo.sim_bridge.evaluate import EvalReport

METHODS = ("dp", "egts", "skillmemo")


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON; the file appears whole or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    tmp.replace(path)


def done(path: Path) -> bool:
    """A result file exists and is not empty: its step is finished."""
    return path.exists() and path.stat().st_size > 0


def read_json(path: Path) -> Any | None:
    return json.loads(path.read_text()) if path.exists() else None


class Record:
    """A dataclass result record: ``to_json()`` and a strict ``from_json()``."""

    def to_json(self) -> dict:
        return asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_json(cls, d: dict):
        if not isinstance(d, dict):
            raise ValueError(f"{cls.__name__}: expected a JSON object, got {type(d).__name__}")
        fs = fields(cls)  # type: ignore[arg-type]
        unknown = set(d) - {f.name for f in fs}
        missing = {f.name for f in fs if f.default is MISSING and f.default_factory is MISSING} - set(d)
        if unknown or missing:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}, missing fields {sorted(missing)}")
        return cls(**d)


@dataclass
class FusionChoice(Record):
    """lambda and delta chosen on the validation seeds of one split and training seed."""

    lam: float
    delta: float
    split: str
    seed: int
    seeds: str = "val"
    grid: list[dict] = field(default_factory=list)  # EvalReport.group_summary()["all"] + lam, delta per cell


@dataclass
class ChunkLatency(Record):
    """Median chunk inference time of one checkpoint, one thread, memory off."""

    ckpt: str
    n_experts: int
    chunk_p50_ms: float
    chunk_p90_ms: float
    ddim_steps: int


@dataclass
class FleetEpisode(Record):
    """One line of a fleet robot's log (study/fleet.py)."""

    robot: str
    episode: int
    task: str
    group: str
    seed: int
    success: bool
    steps: int
    t_end: float  # absolute time.time() when the episode ended
    inserted: int
    feedback: int | None
    status: dict[str, int]  # memory status of each chunk -> count
    latency_ms_p50: float | None
    latency_ms_p99: float | None
    writes_retried: int = 0  # end-of-episode writes delivered only after a retry (same request id)
    writes_undelivered: int = 0  # end-of-episode writes not answered after every retry
    planning: str = "sync"  # "sync": planned inside act(); "async": ahead by robot_bridge's AsyncPlanner
    late_steps: int | None = None  # async: steps held because the next chunk was not ready (None: sync)
    ended: dict | None = None  # why the episode ended: {"why", "safety", servo rate, jitter p99, overruns, sent, refused, filter counts}


@dataclass
class FleetRun(Record):
    """The lifelong fleet run: robots, one bank, its stats sampled over time."""

    bank: str
    capacity: int
    robots: int
    final: dict  # memd's stats of the bank at the end
    t0: float | None  # absolute start of the sample clock
    samples: list[dict]  # {"t", "entries", "prunes", "retrievals", "reliable_fraction", "robots", "server_p50_us"}
    episodes: list[FleetEpisode]
    lam: float
    delta: float

    @classmethod
    def from_json(cls, d: dict) -> "FleetRun":
        d = dict(d)
        d["episodes"] = [FleetEpisode.from_json(e) for e in d.get("episodes", [])]
        return super().from_json(d)


@dataclass
class RunRecord(Record):
    """config.json: the configuration, and the time of every invocation (a resumed run adds one)."""

    config: dict
    stage_seconds: dict[str, float]
    invocations: list[dict]
    wall_seconds: float


@dataclass(frozen=True)
class WorkLayout:
    """The working tree under ``--out``: demos, checkpoints, memd data, fleet logs."""

    root: Path

    def demos(self, split: str) -> Path:
        return self.root / "demos" / split

    def ckpt(self, split: str, method: str, seed: int, n: int | None = None) -> Path:
        """``method`` is ``dp`` or ``egts``; ``n`` an expert count other than the main one."""
        tag = method if n is None else f"{method}-N{n}"
        return self.root / "ckpt" / split / f"{tag}-s{seed}.pt"

    @property
    def memd_dir(self) -> Path:
        return self.root / "memd"

    @property
    def memd_log(self) -> Path:
        return self.root / "memd.log"

    def unseen_demos(self, split: str) -> Path:
        """Expert demos of a split's unseen pairs, for the offline pre-checks only (never trained on)."""
        return self.root / "demos-unseen" / split

    def fleet_log(self, robot: int) -> Path:
        return self.root / "fleet" / f"robot-{robot}.jsonl"


def bank_name(split: str, seed: int, n: int | None = None) -> str:
    """The memd bank of an EGTS checkpoint (``n``: an expert count other than the main one)."""
    return f"{split}-s{seed}" if n is None else f"{split}-N{n}-s{seed}"


@dataclass(frozen=True)
class ResultLayout:
    """The result tree (see the module docstring), with typed readers."""

    root: Path

    # ------------------------------------------------------------------ paths
    @property
    def config(self) -> Path:
        return self.root / "config.json"

    def demos(self, split: str) -> Path:
        return self.root / "demos" / f"{split}.json"

    def train(self, split: str, ckpt: Path) -> Path:
        return self.root / "train" / split / f"{ckpt.stem}.json"

    def memory(self, bank: str) -> Path:
        return self.root / "memory" / f"{bank}.json"

    def sweep(self, split: str, seed: int, lam: float, delta: float) -> Path:
        return self.root / "sweep" / f"{split}-s{seed}-lam{lam}-delta{delta}.json"

    @property
    def fusion_choice(self) -> Path:
        return self.root / "sweep" / "choice.json"

    def eval(self, split: str, method: str, seed: int) -> Path:
        return self.root / "eval" / split / f"{method}-s{seed}.json"

    def diagnostics(self, split: str, seed: int) -> Path:
        return self.root / "diagnostics" / f"{split}-s{seed}.json"

    def precheck(self, split: str, method: str, seed: int) -> Path:
        return self.root / "prechecks" / split / f"{method}-s{seed}.json"

    def ablation(self, n: int, seed: int) -> Path:
        return self.root / "ablation_experts" / f"N{n}-s{seed}.json"

    def ablation_latency(self, n: int) -> Path:
        return self.root / "ablation_experts" / f"N{n}-latency.json"

    def rrd(self, method: str) -> Path:
        return self.root / "rrd" / f"{method}.rrd"

    def rrd_eval(self, method: str) -> Path:
        return self.root / "rrd" / f"{method}.json"

    @property
    def gate_trace(self) -> Path:
        return self.root / "gates" / "trace.json"

    @property
    def fleet(self) -> Path:
        return self.root / "fleet" / "fleet.json"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    def figure(self, name: str) -> Path:
        return self.root / f"{name}.png"

    # ------------------------------------------------------------------ typed readers (None: not there yet)
    @staticmethod
    def _eval(path: Path) -> EvalReport | None:
        d = read_json(path)
        return EvalReport.from_json(d) if d is not None else None

    def load_eval(self, split: str, method: str, seed: int) -> EvalReport | None:
        return self._eval(self.eval(split, method, seed))

    def load_ablation(self, n: int, seed: int) -> EvalReport | None:
        return self._eval(self.ablation(n, seed))

    def load_fusion_choice(self) -> FusionChoice | None:
        d = read_json(self.fusion_choice)
        return FusionChoice.from_json(d) if d is not None else None

    def load_latency(self, n: int) -> ChunkLatency | None:
        d = read_json(self.ablation_latency(n))
        return ChunkLatency.from_json(d) if d is not None else None

    def load_fleet(self) -> FleetRun | None:
        d = read_json(self.fleet)
        return FleetRun.from_json(d) if d is not None else None

    def load_run(self) -> RunRecord | None:
        d = read_json(self.config) if done(self.config) else None
        return RunRecord.from_json(d) if d is not None else None

    def load_diagnostics(self, split: str, seed: int) -> dict | None:
        """policy_client.analysis's ``{"split", "seed", "routing", "sensitivity"}``."""
        return read_json(self.diagnostics(split, seed))

    def load_precheck(self, split: str, method: str, seed: int) -> dict | None:
        """policy_client.diagnostics.precheck's report plus ``split``, ``method``, ``seed``, ``feature_space``."""
        return read_json(self.precheck(split, method, seed))

    def load_gate_trace(self) -> dict | None:
        """``{"task", "split", "egts": {...}, "skillmemo": {...}}`` (experiment.gate_trace)."""
        return read_json(self.gate_trace)
