"""study/research/fewshot_objective: the run order, block claims shared by several eval processes, and the
paired summary over training seeds (from block files as the eval stage writes them)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from skillmemo.study.research import fewshot_objective as O
from skillmemo.study.common import write_json
from skillmemo.study.stats import paired_difference


def test_schedule_runs_the_core_block_by_block_then_each_control():
    cfg = O.ObjectiveStudyConfig(seeds=(0, 1), blocks=2, control_blocks=1, arms=("base-m", "regent-goal-m", "base-m-2x"))
    s = O.schedule(cfg)
    assert s[:4] == [("base-m", 0, 0), ("regent-goal-m", 0, 0), ("base-m", 1, 0), ("regent-goal-m", 1, 0)]
    assert s[4:8] == [("base-m", 0, 1), ("regent-goal-m", 0, 1), ("base-m", 1, 1), ("regent-goal-m", 1, 1)]
    assert s[8:] == [("base-m-2x", 0, 0), ("base-m-2x", 1, 0)]
    with pytest.raises(ValueError, match="ObjectiveStudyConfig.arms="):
        O.ObjectiveStudyConfig(arms=("base-m", "nope"))


def test_a_block_is_claimed_by_one_process_and_a_dead_claim_is_taken_over(tmp_path):
    p = tmp_path / "blocks" / "base-m-s0-b0.json"
    assert O.claim(p)
    assert not O.claim(p)  # held by this (live) process
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout
    p.with_suffix(".claim").write_text(dead.strip())
    assert O.claim(p)  # its process is gone
    assert p.with_suffix(".claim").read_text() == str(os.getpid())
    p.with_suffix(".claim").unlink()
    p.write_text("{}")  # the block is done: nobody claims it, and no claim file is left behind
    assert not O.claim(p) and not p.with_suffix(".claim").exists()


def _write_block(out, arm, seed, block, outcomes):
    write_json(O.block_path(out, arm, seed, block),
                     {"arm": arm, "seed": seed, "block": block, "seed_offset": 1000 + 25 * block, "episodes_per_pair": 25,
                      "outcomes": outcomes, "wall_seconds": 1.0})


def test_summary_pairs_on_training_seed_pair_and_test_seed(tmp_path):
    pytest.importorskip("matplotlib")  # the summary draws its plot (the viz extra; the core-only CI venv has none)
    rng = np.random.default_rng(0)
    pairs = ("strawberry->plate", "lemon->bowl")
    truth = {"base-m": [], "regent-goal-m": []}
    for seed in (0, 1):
        for arm, p in (("base-m", 0.3), ("regent-goal-m", 0.5)):
            oc = {pr: {str(2_001_000 + i): bool(rng.random() < p) for i in range(25)} for pr in pairs}
            _write_block(tmp_path, arm, seed, 0, oc)
            truth[arm] += [oc[pr][s] for pr in pairs for s in sorted(oc[pr])]
    s = O.summarise(tmp_path)
    ref = paired_difference(list(zip(truth["regent-goal-m"], truth["base-m"])))
    got = s["comparisons"]["regent-goal-m - base-m"]["pooled"]
    assert got["n"] == 100 and got["diff"] == pytest.approx(ref["diff"]) and got["ci"] == pytest.approx(ref["ci"])
    assert set(s["comparisons"]["regent-goal-m - base-m"]["per_seed"]) == {"0", "1"}
    v = s["verdict"]
    assert v["holds"] == (ref["diff"] >= 0.10 and ref["ci"][0] > 0)
    md = (tmp_path / "summary.md").read_text()
    assert "regent-goal-m - base-m" in md and ("HOLDS" in md) == v["holds"]
    assert json.loads((tmp_path / "summary.json").read_text())["rates"]["base-m"]["n"] == 100
    assert (tmp_path / "objective.png").stat().st_size > 0


def test_the_recipe_pair_runs_block_by_block_and_trains_on_the_converged_recipe():
    from skillmemo.study.experiment import RECIPE

    cfg = O.ObjectiveStudyConfig(seeds=(0,), blocks=2, arms=("base-m-recipe", "regent-goal-m-recipe", "base-m-2x"))
    assert O.schedule(cfg) == [("base-m-recipe", 0, 0), ("regent-goal-m-recipe", 0, 0), ("base-m-recipe", 0, 1),
                               ("regent-goal-m-recipe", 0, 1), ("base-m-2x", 0, 0), ("base-m-2x", 0, 1)]
    for arm, base in (("base-m-recipe", "base-m"), ("regent-goal-m-recipe", "regent-goal-m")):
        start, extra = O.ARMS[arm]
        assert start == base and extra["steps"] == O.RECIPE_STEPS and extra["checkpoint_every"] > 0
        assert {k: extra[k] for k in RECIPE} == RECIPE


def test_the_recipe_pair_is_compared_and_carries_the_verdict(tmp_path):
    pytest.importorskip("matplotlib")
    rng = np.random.default_rng(1)
    pair = "strawberry->plate"
    truth = {}
    for arm, p in (("base-m-recipe", 0.6), ("regent-goal-m-recipe", 0.62)):
        oc = {pair: {str(2_001_000 + i): bool(rng.random() < p) for i in range(25)}}
        _write_block(tmp_path, arm, 0, 0, oc)
        truth[arm] = [oc[pair][s] for s in sorted(oc[pair])]
    s = O.summarise(tmp_path)
    ref = paired_difference(list(zip(truth["regent-goal-m-recipe"], truth["base-m-recipe"])))
    got = s["comparisons"]["regent-goal-m-recipe - base-m-recipe"]["pooled"]
    assert got["n"] == 25 and got["diff"] == pytest.approx(ref["diff"])
    assert s["verdict"]["comparison"] == "regent-goal-m-recipe - base-m-recipe" and s["verdict"]["n"] == 25
