"""skillmemo-study selffill: three arms over the same sequence of tabletop episodes, a bank that grows
only by the successes before each episode, resume from the result files, and the paired summary.

The run is tiny (a barely trained retrieval-conditioned policy, 2 pairs x 2 episodes, 25 steps), so
it checks the bookkeeping the real run relies on, not an effect."""

import json
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

from skillmemo.policy_client.checkpoint import save_checkpoint  # noqa: E402
from skillmemo.policy_client.config import TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import load_episodes  # noqa: E402
from skillmemo.policy_client.trainer import train_policy  # noqa: E402
from skillmemo.sim_bridge.collect import collect_demos  # noqa: E402
from skillmemo.study.research import fewshot  # noqa: E402
from skillmemo.study.research import selffill as S  # noqa: E402

torch.set_num_threads(1)
pytestmark = pytest.mark.timeout(1500)  # generous: collection, training and rollouts on a loaded machine

TINY = dict(latent_dim=16, encoder_hidden=32, channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4,
            diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4, n_experts=3, retrieval_cond=2)
PAIRS = ("lemon->plate", "butter->bowl")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("sf")
    collect_demos(list(PAIRS), 2, d / "demos", progress=False)
    tc = TrainConfig(steps=20, batch_size=16, progress=False, num_threads=1, retrieval_dims=fewshot.goal_dims())
    res, ds = train_policy(d / "demos", TINY, tc)
    save_checkpoint(d / "p.pt", res.policy, tc, ds.task_names)
    return d


def _cfg(d, **kw):
    return S.SelfFillConfig(ckpt=str(d / "p.pt"), demos=str(d / "demos"), work=str(d / "work"), out=str(d / "out"),
                            pairs=PAIRS, episodes=2, max_steps=25, block=1, **kw)


def test_arms_run_the_same_episodes_and_resume_to_the_same_result(trained):
    cfg = _cfg(trained)
    assert len(S.run_arm(cfg, "off", until=1)["episodes"]) == 1  # the lockstep's step: up to episode 1 only
    res = {a: S.run_arm(cfg, a) for a in S.ARMS}  # "off" resumes from there
    sched = S.schedule(cfg)
    assert [p for p, _ in sched] == list(PAIRS) * 2 and sched[0][1] == sched[1][1] != sched[2][1]
    for a, r in res.items():
        assert [(e["pair"], e["seed"]) for e in r["episodes"]] == sched, a
    m0 = res["frozen"]["bank_start_entries"]
    assert m0 == sum(len(e) for e in load_episodes(str(trained / "demos")))  # one entry per demo step
    assert all(e["bank_entries"] == m0 for e in res["frozen"]["episodes"])
    assert all(e["bank_entries"] == 0 and e["top1_similarity"] is None for e in res["off"]["episodes"])
    grown = [m0] + [e["bank_entries"] for e in res["self-filling"]["episodes"]]
    # episode i's bank holds the start bank and one entry per step of each earlier success
    for i, e in enumerate(res["self-filling"]["episodes"]):
        before = m0 + sum(x["steps"] for x in res["self-filling"]["episodes"][:i] if x["success"])
        assert e["bank_entries"] == before
        assert 0.0 <= e["own_top1_share"] <= 1.0 and (e["own_top1_share"] == 0.0 or before > m0)
    assert grown[-1] >= m0
    # the same policy, bank and noise seed on the same (pair, seed): the frozen arm's first episode equals
    # the self-filling arm's (nothing was added before it)
    assert res["frozen"]["episodes"][0] == {**res["self-filling"]["episodes"][0], "own_top1_share": None}
    # resume: drop the last two episodes of an arm's file, rerun, get the same episodes back
    p = trained / "out" / "arms" / "frozen.json"
    full = json.loads(p.read_text())
    p.write_text(json.dumps({**full, "episodes": full["episodes"][:2]}))
    again = S.run_arm(cfg, "frozen")
    assert again["episodes"] == full["episodes"]


def test_summary_pairs_the_arms_on_pair_and_seed(trained):
    pytest.importorskip("matplotlib")
    cfg = _cfg(trained)
    for a in S.ARMS:
        S.run_arm(cfg, a)
    s = S.summarise(cfg)
    assert set(s["comparisons"]) == {"self-filling - frozen", "self-filling - off", "frozen - off"}
    assert all(c["all"]["n"] == 4 for c in s["comparisons"].values())
    assert s["comparisons"]["frozen - off"]["last_third"]["n"] == 2  # episodes 2 and 3 of 4 (index >= 2*4//3)
    assert (trained / "out" / "selffill.png").stat().st_size > 0
    assert "| self-filling |" in (trained / "out" / "summary.md").read_text()


def test_config_errors_name_the_field(trained, tmp_path):
    with pytest.raises(ValueError, match="SelfFillConfig.arms="):
        _cfg(trained, arms=("self-filling", "nope"))
    with pytest.raises(ValueError, match="SelfFillConfig.ckpt="):
        S.SelfFillConfig(ckpt=str(tmp_path / "nope.pt"), demos=str(trained / "demos"))
    r = subprocess.run([sys.executable, "-m", "skillmemo.study.cli", "selffill", "--ckpt", str(tmp_path / "nope.pt"),
                        "--demos", str(trained / "demos"), "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "SelfFillConfig.ckpt=" in r.stderr and not (tmp_path / "o").exists()
