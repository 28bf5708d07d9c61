"""The one config style (skillmemo.protocol.config): fields, validation, derived flags, scalar checks."""

import argparse
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest

from skillmemo.protocol import keys
from skillmemo.protocol.config import (
    Config,
    add_config_flags,
    config_from_args,
    describe,
    is_int,
    is_number,
    opt,
)
from skillmemo.protocol.errors import ErrorCode, MemoryRejected

SPLITS = ("single", "comp1", "comp2")


@dataclass
class Study(Config):
    """What the study's ExperimentConfig and the fleet robot need from the helpers."""

    preset: str = opt("smoke", "preset", choices=("smoke", "paper"))
    splits: tuple = opt(("comp1",), "task splits", choices=SPLITS, min_len=1)
    seeds: tuple = opt((0,), "training seeds", min=0, min_len=1)
    sweep_lam: tuple = opt((0.5,), "lambda values", min=0.0, max=1.0)
    expert_counts: tuple = opt((), "N values of the ablation", of="int", min=1)
    robots: tuple = opt(("robot-1",), "robot ids", of="name")
    delta: float = opt(None, "delta (None = the bank's)", kind="float", min=-1.0, max=1.0)
    deadline_s: float = opt(0.02, "per-chunk deadline, s", min=0.0, flag="--deadline")
    top_n: int = opt(4, "entries per query", min=1)
    insert: bool = opt(True, "insert successful episodes")
    model: dict = opt({}, "ModelConfig overrides")
    note: argparse.Namespace = opt(factory=argparse.Namespace, help="not a flag", cli=False)


def parse(argv, **defaults):
    ap = argparse.ArgumentParser()
    add_config_flags(ap, Study)
    return config_from_args(Study, ap.parse_args(argv), **defaults)


@pytest.mark.parametrize("kw, msg", [
    ({"preset": "huge"}, "Study.preset='huge' must be one of ['smoke', 'paper']"),
    ({"splits": ("comp1", "comp9")}, "Study.splits=('comp1', 'comp9') has 'comp9' at [1], which must be one of"),
    ({"splits": ()}, "Study.splits=() must have at least 1 item(s)"),
    ({"seeds": (0, -1)}, "Study.seeds=(0, -1) has -1 at [1], which must be >= 0"),
    ({"seeds": (0, True)}, "Study.seeds=(0, True) has True at [1], which must be an integer"),
    ({"seeds": "0,1"}, "Study.seeds='0,1' must be a tuple of int items"),
    ({"sweep_lam": (0.5, 1.5)}, "Study.sweep_lam=(0.5, 1.5) has 1.5 at [1], which must be <= 1.0"),
    ({"sweep_lam": (float("nan"),)}, "which must be a finite number"),
    ({"expert_counts": (0,)}, "Study.expert_counts=(0,) has 0 at [0], which must be >= 1"),
    ({"robots": ("robot 1",)}, "Study.robots=('robot 1',) has 'robot 1' at [0], which must match"),
    ({"delta": 2}, "Study.delta=2 must be <= 1.0"),
    ({"delta": "high"}, "Study.delta='high' must be a finite number"),
    ({"deadline_s": None}, "Study.deadline_s=None must not be None"),
    ({"top_n": 2.0}, "Study.top_n=2.0 must be an integer"),
    ({"insert": 1}, "Study.insert=1 must be a bool"),
    ({"model": []}, "Study.model=[] must be a dict"),
    ({"note": 3}, "Study.note=3 must be a Namespace"),
])
def test_errors_name_class_field_and_value(kw, msg):
    with pytest.raises(ValueError) as ei:
        Study(**kw)
    assert msg in str(ei.value)


def test_valid_values_are_normalised():
    s = Study(seeds=[1, np.int64(2)], sweep_lam=[0, np.float32(0.25)], delta=None, top_n=np.int64(3))
    assert s.seeds == (1, 2) and type(s.seeds[1]) is int
    assert s.sweep_lam == (0, 0.25) and type(s.sweep_lam[1]) is float
    assert s.top_n == 3 and type(s.top_n) is int
    assert Study.from_dict({k: v for k, v in s.to_dict().items() if k != "note"}) == s
    with pytest.raises(ValueError, match=r"Study: unknown fields \['stepz'\]"):
        Study.from_dict({"stepz": 1})
    assert Study().model == {} and Study().model is not Study().model  # no shared mutable default
    assert "deadline_s = 0.02: per-chunk deadline, s" in describe(Study)


def test_flags_are_derived_from_the_fields():
    assert parse([]) == Study()  # a flag not given keeps the default
    s = parse(["--preset", "paper", "--splits", "comp1,comp2", "--seeds", "0,1,2", "--sweep-lam", "0.25, 0.75",
               "--expert-counts", "1,2", "--robots", "r1,r2", "--delta", "0.3", "--deadline", "0.05",
               "--top-n", "8", "--no-insert", "--model", '{"n_blocks": 2}'])
    assert s == Study(preset="paper", splits=("comp1", "comp2"), seeds=(0, 1, 2), sweep_lam=(0.25, 0.75),
                      expert_counts=(1, 2), robots=("r1", "r2"), delta=0.3, deadline_s=0.05, top_n=8,
                      insert=False, model={"n_blocks": 2})
    assert parse(["--delta", "none"], delta=0.5).delta is None  # an explicit None beats a fallback
    assert parse([], delta=0.5).delta == 0.5 and parse(["--delta", "0.1"], delta=0.5).delta == 0.1
    ap = argparse.ArgumentParser()
    add_config_flags(ap, Study)
    assert "--note" not in ap.format_help() and "--deadline-s" not in ap.format_help()
    assert "(one of smoke, paper) (default 'smoke')" in " ".join(ap.format_help().split())


@pytest.mark.parametrize("argv", [["--top-n", "four"], ["--seeds", "0,x"], ["--model", "[1]"], ["--delta", "high"]])
def test_unparsable_flags_are_usage_errors(argv):
    ap = argparse.ArgumentParser()
    add_config_flags(ap, Study)
    with pytest.raises(SystemExit) as ei:
        ap.parse_args(argv)
    assert ei.value.code == 2


def test_bad_field_declarations_fail_at_import_time():
    with pytest.raises(TypeError):
        opt(0.5, "old style", float=True)  # the old policy_client metadata keys are gone, loudly
    with pytest.raises(TypeError, match="needs kind="):
        opt(None, "a nullable of unknown kind")
    with pytest.raises(TypeError, match="needs of="):
        opt((), "an empty tuple of unknown items")
    with pytest.raises(TypeError, match="exactly one"):
        opt(1, "both", factory=int)


def test_is_int_and_is_number_refuse_bools():
    assert is_int(3) and is_int(np.int64(3)) and is_int(np.uint8(3))
    assert not any(is_int(v) for v in (True, np.bool_(True), 3.0, "3", None))
    assert is_number(3) and is_number(2.5) and is_number(np.float32(0.5)) and is_number(np.int32(1))
    assert not any(is_number(v) for v in (False, float("nan"), float("inf"), "1", None, 1j))
    assert is_number(float("inf"), finite=False)


BAD_NAMES = ["ref\n", "ref\x00", "a\x00b", "a*", "*", "a/b", "x" * 65, "", " ref", "-ref", "_admin"]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_bad_names_refused_by_the_key_builder_and_the_config_validator(name):
    from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig

    with pytest.raises(MemoryRejected) as ei:
        keys.bank_key(name, "retrieve")
    assert ei.value.code is ErrorCode.BAD_REQUEST
    for cls in (FusionConfig, MemoryBuildConfig):
        with pytest.raises(ValueError, match=rf"{cls.__name__}\.bank="):
            cls(bank=name)
    with pytest.raises(ValueError, match=r"Study\.robots="):
        Study(robots=(name,))


def test_good_names_accepted_by_both():
    from skillmemo.policy_client.config import FusionConfig

    for name in ("x" * 64, "skills-1.v2_a", "0"):
        assert keys.bank_key(name, "insert").endswith(f"/{name}/insert")
        assert FusionConfig(bank=name).bank == name


def test_config_module_needs_neither_numpy_nor_torch():
    code = ("import sys, skillmemo.protocol.config, skillmemo.protocol.defaults; "
            "bad = {'numpy', 'torch', 'zenoh'} & set(sys.modules); assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
