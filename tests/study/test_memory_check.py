"""skillmemo-study memory-check: pre-checks, paired memory on/off closed loop and a verdict page, on the
point mass (tests/pointmass_env.py, in-process), on the same env installed as a plug-in (entry point of
group skillmemo.envs, through the CLI in a subprocess) and on the pybullet tabletop.

The runs are tiny (a few episodes, a barely trained policy), so the paired interval is wide: the test
checks the page's structure and that the verdict is the one the printed interval gives, which at this
n is "cannot tell".  The verdict rule itself is tested on constructed outcomes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent
sys.path.insert(0, str(TESTS))

import pointmass_env as P  # noqa: E402

from skillmemo.policy_client.checkpoint import save_checkpoint  # noqa: E402
from skillmemo.policy_client.config import TrainConfig  # noqa: E402
from skillmemo.policy_client.trainer import train_policy  # noqa: E402
from skillmemo.sim_bridge.collect import collect_demos  # noqa: E402
from skillmemo.study.memory_check import MemoryCheckConfig, n_to_tell, run_check, verdict_of  # noqa: E402
from skillmemo.study.stats import paired_difference  # noqa: E402

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(1500)  # generous: tiny runs, but collection, training and rollouts on a loaded machine

TINY = dict(latent_dim=16, encoder_hidden=32, channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4,
            diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4, n_experts=3)
SMALL_CHECK = dict(episodes=2, n_boot=100, n_sensitivity=16, delta=-1.0)  # delta -1: every retrieval fuses


def _train(demos: Path, ckpt: Path, steps: int = 60) -> Path:
    tc = TrainConfig(steps=steps, batch_size=32, progress=False, num_threads=1)
    res, ds = train_policy(demos, TINY, tc)
    save_checkpoint(ckpt, res.policy, tc, ds.task_names)
    return ckpt


@pytest.fixture(scope="module")
def pointmass(tmp_path_factory):
    d = tmp_path_factory.mktemp("pm")
    collect_demos(["target 0", "target 1", "target 2"], 5, d / "demos", env_factory=P.make_env, env_args={"n_targets": 3},
                  demonstrator=P.make_demonstrator, demonstrator_args={"noise": 0.1}, progress=False)
    return d / "demos", _train(d / "demos", d / "p.pt")


def check_page(out: Path, rep: dict, tasks: list[str]) -> None:
    """The page's structure, and a verdict that follows from its own interval."""
    page = (out / "memory_check.md").read_text()
    js = json.loads((out / "memory_check.json").read_text())
    assert (out / "memory_check.png").stat().st_size > 0
    p = js["paired"]
    assert p["n"] == rep["paired"]["n"] == sum(n for _, n in js["arms"]["on"]["per_task"].values())
    assert js["verdict"] == verdict_of(p)
    lo, hi = p["ci"]
    assert lo <= p["diff"] <= hi
    assert js["verdict"] == "cannot tell at this n" and lo <= 0 <= hi  # at this n the interval is wide
    assert js["n_to_tell"]["n"] > p["n"]
    assert f"**Verdict: {js['verdict']}.**" in page
    assert f"[{100 * lo:+.1f}, {100 * hi:+.1f}]" in page  # the interval is printed
    assert f"Roughly **{js['n_to_tell']['n']}** paired episodes" in page
    for section in ("## Closed loop", "fused share of chunks", "mean similarity", "## Pre-checks P0-P3",
                    "## How each figure reads on a benchmark with one token per task", "**P3**", "## Command"):
        assert section in page, section
    assert sorted(js["arms"]["on"]["per_task"]) == sorted(js["arms"]["off"]["per_task"]) == sorted(tasks)
    # paired: both arms ran the same (task, seed) episodes
    assert {t: sorted(v) for t, v in js["outcomes"]["on"].items()} == {t: sorted(v) for t, v in js["outcomes"]["off"].items()}
    assert 0.0 <= js["arms"]["on"]["fused_share"] <= 1.0 and js["arms"]["off"]["fused_share"] is None
    assert js["demo_states"]["chunks"] > 0 and js["demo_states"]["mean_similarity"] is not None
    for k in ("P0", "P1", "P2", "P3"):
        assert k in js["prechecks"]
    assert js["p3_defined_on"].startswith("held-out demos")  # no unseen pairs given


def test_memory_check_on_the_point_mass(pointmass, tmp_path):
    demos, ck = pointmass
    cfg = MemoryCheckConfig(ckpt=str(ck), demos=str(demos), out=str(tmp_path / "mc"), env_factory="pointmass_env:make_env",
                            env_args={"n_targets": 3}, seeds="val", **SMALL_CHECK)
    rep = run_check(cfg)
    check_page(tmp_path / "mc", rep, ["target 0", "target 1", "target 2"])
    assert rep["paired"]["n"] == 6


def test_memory_check_on_a_plugin_env_through_the_cli(pointmass, tmp_path):
    """The point mass installed as a plug-in: an entry point of group skillmemo.envs, by name, via the CLI."""
    demos, ck = pointmass
    plug = tmp_path / "plugins" / "pointmass_plugin-0.1.dist-info"
    plug.mkdir(parents=True)
    (plug / "METADATA").write_text("Metadata-Version: 2.1\nName: pointmass-plugin\nVersion: 0.1\n")
    (plug / "entry_points.txt").write_text("[skillmemo.envs]\npointmass = pointmass_env:make_env\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(plug.parent), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    out = tmp_path / "mc"
    args = ["--env-factory", "pointmass", "--env-args", '{"n_targets": 3}', "--tasks", "target 0,target 2", "--ckpt", str(ck),
            "--demos", str(demos), "--out", str(out), "--episodes", "3", "--n-boot", "100", "--n-sensitivity", "16"]
    p = subprocess.run([sys.executable, "-m", "skillmemo.study.cli", "memory-check", *args], env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    js = json.loads((out / "memory_check.json").read_text())
    assert js["env"] == "pointmass" and f"verdict: {js['verdict']}" in p.stdout
    check_page(out, js, ["target 0", "target 2"])
    # a bad value is a clear error naming the field, exit 2, nothing written
    bad = subprocess.run([sys.executable, "-m", "skillmemo.study.cli", "memory-check", "--ckpt", str(tmp_path / "nope.pt"),
                          "--demos", str(demos), "--out", str(tmp_path / "bad")], env=env, capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "MemoryCheckConfig.ckpt=" in bad.stderr and not (tmp_path / "bad").exists()


def test_memory_check_on_the_tabletop(tmp_path):
    pytest.importorskip("pybullet")
    tasks = ["lemon->plate", "butter->bowl"]
    collect_demos(tasks, 3, tmp_path / "demos", progress=False)
    ck = _train(tmp_path / "demos", tmp_path / "p.pt", steps=30)
    cfg = MemoryCheckConfig(ckpt=str(ck), demos=str(tmp_path / "demos"), out=str(tmp_path / "mc"), env_args={"max_steps": 25},
                            **SMALL_CHECK)
    rep = run_check(cfg)
    check_page(tmp_path / "mc", rep, ["lemon->plate", "butter->bowl"])  # the report names tabletop tasks by their short form


def test_verdict_comes_from_the_interval():
    helps = [(True, False)] * 30 + [(True, True)] * 30 + [(False, False)] * 40
    hurts = [(b, a) for a, b in helps]
    tie = [(True, False)] * 3 + [(False, True)] * 3 + [(False, False)] * 4
    assert verdict_of(paired_difference(helps)) == "helps" and paired_difference(helps)["ci"][0] > 0
    assert verdict_of(paired_difference(hurts)) == "hurts" and paired_difference(hurts)["ci"][1] < 0
    assert verdict_of(paired_difference(tie)) == "cannot tell at this n"
    # the n that would tell: more than this n, and a larger effect needs fewer episodes
    small = paired_difference([(True, False)] * 4 + [(False, True)] * 2 + [(False, False)] * 14)
    big = paired_difference([(True, False)] * 6 + [(False, False)] * 14)
    assert n_to_tell(small)["n"] > n_to_tell(big)["n"] and n_to_tell(small)["n"] > small["n"]
    same = paired_difference([(False, False)] * 10)
    assert "no discordant pair" in n_to_tell(same)["basis"] and n_to_tell(same)["n"] > 10


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match=r"MemoryCheckConfig.ckpt='' is required"):
        MemoryCheckConfig(demos=str(tmp_path), out=str(tmp_path))
    with pytest.raises(ValueError, match=r"MemoryCheckConfig.episodes=0"):
        MemoryCheckConfig(ckpt=str(tmp_path), demos=str(tmp_path), out=str(tmp_path), episodes=0)
