"""Task vocabulary, instructions, the paper's task splits, and the seed ranges (numpy only).

A task is "put <object> in/on <receptacle>".  Its *task tokens* are ``[object_index,
receptacle_index]`` into the two fixed vocabularies below, so a policy can embed each slot
separately and meet an unseen pair of known slots (see ``protocol/episodes.py``).

Splits follow the paper's real-world tables:

==============  ===========================================  =============================================
split           train (demonstrations)                       test (evaluated)
==============  ===========================================  =============================================
``single``      the five single tasks                        the same five tasks
``comp1``       strawberry->bowl, lemon->plate               seen: the two train tasks;
                                                             unseen: strawberry->plate, lemon->bowl
``comp2``       comp1 train + butter->pot                    seen: the three train tasks; unseen:
                                                             strawberry->pot, lemon->pot, butter->bowl,
                                                             butter->plate
``all_pairs``   every object x receptacle pair (20)          the same (used to validate the expert)
==============  ===========================================  =============================================

Seed ranges (a seed fixes the layout of one episode; the task is chosen separately, so the
same seed gives comparable layouts across tasks and methods).  They are disjoint, and the
collection and evaluation code refuse a seed outside the range they are meant for:

* ``TRAIN_SEEDS`` = [0, 1_000_000): demonstration collection;
* ``VAL_SEEDS``   = [1_000_000, 2_000_000): tuning and checkpoint selection;
* ``TEST_SEEDS``  = [2_000_000, 3_000_000): the reported evaluations.  Never tune on these.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

OBJECTS: tuple[str, ...] = ("strawberry", "lemon", "corn", "butter", "chip_bucket")
RECEPTACLES: tuple[str, ...] = ("bowl", "plate", "pot", "table")
NUM_OBJECTS = len(OBJECTS)
NUM_RECEPTACLES = len(RECEPTACLES)
# Token vocabulary sizes per slot, for sizing a policy's embeddings: tokens[0] < 5, tokens[1] < 4.
TOKEN_VOCAB_SIZES: tuple[int, ...] = (NUM_OBJECTS, NUM_RECEPTACLES)
PREPOSITION = {"bowl": "in", "pot": "in", "plate": "on", "table": "on"}

TRAIN_SEEDS = range(0, 1_000_000)
VAL_SEEDS = range(1_000_000, 2_000_000)
TEST_SEEDS = range(2_000_000, 3_000_000)
SEED_RANGES = {"train": TRAIN_SEEDS, "val": VAL_SEEDS, "test": TEST_SEEDS}


@dataclass(frozen=True, order=True)
class Task:
    """One instruction: put ``obj`` (from ``OBJECTS``) in/on ``receptacle`` (from ``RECEPTACLES``)."""

    obj: str
    receptacle: str

    def __post_init__(self):
        if self.obj not in OBJECTS:
            raise ValueError(f"Task.obj={self.obj!r} is not one of {OBJECTS}")
        if self.receptacle not in RECEPTACLES:
            raise ValueError(f"Task.receptacle={self.receptacle!r} is not one of {RECEPTACLES}")

    @property
    def text(self) -> str:
        """The instruction, e.g. ``"put chip bucket on table"``."""
        return f"put {self.obj.replace('_', ' ')} {PREPOSITION[self.receptacle]} {self.receptacle}"

    @property
    def short(self) -> str:
        """Compact name, e.g. ``"chip_bucket->table"``."""
        return f"{self.obj}->{self.receptacle}"

    @property
    def tokens(self) -> np.ndarray:
        """(2,) int64: ``[object_index, receptacle_index]``."""
        return np.array([OBJECTS.index(self.obj), RECEPTACLES.index(self.receptacle)], dtype=np.int64)

    @classmethod
    def from_tokens(cls, tokens) -> "Task":
        t = np.asarray(tokens).reshape(-1)
        if t.shape != (2,) or not (0 <= t[0] < NUM_OBJECTS and 0 <= t[1] < NUM_RECEPTACLES):
            raise ValueError(f"task tokens {t.tolist()} are not [object<{NUM_OBJECTS}, receptacle<{NUM_RECEPTACLES}]")
        return cls(OBJECTS[int(t[0])], RECEPTACLES[int(t[1])])

    def __str__(self) -> str:
        return self.text


_TEXT_RE = re.compile(r"^\s*put\s+(?:the\s+)?(.+?)\s+(?:in|into|on|onto)\s+(?:the\s+)?(\w+)\s*$", re.I)


def parse_task(spec: "str | Task") -> Task:
    """A :class:`Task` from ``"put lemon on plate"``, ``"lemon->plate"`` or ``"lemon:plate"``."""
    if isinstance(spec, Task):
        return spec
    s = str(spec).strip()
    for sep in ("->", ":"):
        if sep in s:
            a, b = (x.strip().lower().replace(" ", "_") for x in s.split(sep, 1))
            return Task(a, b)
    m = _TEXT_RE.match(s)
    if not m:
        raise ValueError(f"cannot parse task {spec!r}: use 'put X in/on Y' or 'X->Y' with X in {OBJECTS}, Y in {RECEPTACLES}")
    return Task(m.group(1).strip().lower().replace(" ", "_"), m.group(2).lower())


SINGLE_TASKS: tuple[Task, ...] = (
    Task("strawberry", "bowl"),
    Task("lemon", "plate"),
    Task("corn", "pot"),
    Task("butter", "pot"),
    Task("chip_bucket", "table"),
)
ALL_PAIRS: tuple[Task, ...] = tuple(Task(o, r) for o in OBJECTS for r in RECEPTACLES)


@dataclass(frozen=True)
class Split:
    """A named train/test split.  ``test_seen`` are evaluated beside ``test_unseen`` (paper tables)."""

    name: str
    train: tuple[Task, ...]
    test_unseen: tuple[Task, ...]
    description: str = ""

    @property
    def test_seen(self) -> tuple[Task, ...]:
        return tuple(t for t in self.train if t not in self.test_unseen)

    @property
    def eval_tasks(self) -> tuple[Task, ...]:
        """Everything to evaluate: seen tasks first, then unseen ones (no duplicates)."""
        return self.test_seen + self.test_unseen

    def is_seen(self, task: Task) -> bool:
        return task in self.train


COMP1_TRAIN = (Task("strawberry", "bowl"), Task("lemon", "plate"))
COMP2_TRAIN = COMP1_TRAIN + (Task("butter", "pot"),)

SPLITS: dict[str, Split] = {
    "single": Split("single", SINGLE_TASKS, (), "the paper's five single tasks, trained and tested on the same"),
    "comp1": Split(
        "comp1", COMP1_TRAIN, (Task("strawberry", "plate"), Task("lemon", "bowl")),
        "composition 1: two seen pairs, test the two swapped pairs",
    ),
    "comp2": Split(
        "comp2",
        COMP2_TRAIN,
        (Task("strawberry", "pot"), Task("lemon", "pot"), Task("butter", "bowl"), Task("butter", "plate")),
        "composition 2: three seen pairs, test four recombinations",
    ),
    "all_pairs": Split("all_pairs", ALL_PAIRS, (), "every object x receptacle pair"),
}


def get_split(name: str) -> Split:
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}; known: {sorted(SPLITS)}")
    return SPLITS[name]


def resolve_tasks(spec: str) -> tuple[Task, ...]:
    """Tasks from a split name (its eval tasks), ``"<split>:train"``, or a comma list of task specs."""
    spec = spec.strip()
    if spec in SPLITS:
        return get_split(spec).eval_tasks
    if spec.endswith(":train") and spec[: -len(":train")] in SPLITS:
        return get_split(spec[: -len(":train")]).train
    return tuple(parse_task(s) for s in spec.split(",") if s.strip())


def seeds_for(kind: str, n: int, offset: int = 0) -> list[int]:
    """The first ``n`` seeds (after ``offset``) of range ``kind`` ("train", "val" or "test")."""
    if kind not in SEED_RANGES:
        raise ValueError(f"seed range {kind!r} is not one of {sorted(SEED_RANGES)}")
    r = SEED_RANGES[kind]
    if n < 0 or offset < 0 or offset + n > len(r):
        raise ValueError(f"seeds_for({kind!r}, n={n}, offset={offset}) leaves the range {r}")
    return list(r[offset : offset + n])


def check_seeds(kind: str, seeds) -> None:
    """Raise if any seed is outside range ``kind`` (so train and test never mix by accident)."""
    r = SEED_RANGES[kind]
    bad = [s for s in seeds if s not in r]
    if bad:
        raise ValueError(f"seeds {bad[:5]}{'...' if len(bad) > 5 else ''} are outside the {kind} range [{r.start}, {r.stop})")
