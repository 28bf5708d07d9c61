"""The one rollout loop (skillmemo.protocol.rollout) over a non-tabletop ManipulationEnv, and the checkpoint factory."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
local = pytest.importorskip("skillmemo.memory_server.local")

from policy_synth import ACT_DIM, TINY_MODEL, ReachEnv, make_episode  # noqa: E402

from skillmemo.policy_client.checkpoint import save_checkpoint  # noqa: E402
from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.memory import build_memory  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.policy_client.runtime import load_policy  # noqa: E402
from skillmemo.protocol.contracts import ManipulationEnv  # noqa: E402
from skillmemo.protocol.rollout import run_episode  # noqa: E402

torch.set_num_threads(1)

CFG = dict(TINY_MODEL)


class Replay:
    """Replays a demonstration's actions (a policy without learning)."""

    def __init__(self, ep):
        self.ep, self.t = ep, 0

    def reset(self, task, task_tokens):
        self.t = 0

    def act(self, obs):
        a = self.ep.action[min(self.t, len(self.ep) - 1)]
        self.t += 1
        return a


def test_env_contract_and_replayed_demo_succeeds():
    env = ReachEnv(1, 0)
    assert isinstance(env, ManipulationEnv)
    ep = make_episode(1, 0, seed=5, noise=0.0)
    res = run_episode(env, Replay(ep), seed=5)
    assert res.success and res.steps <= 40
    np.testing.assert_allclose(res.episode.obs[0], ep.obs[0])
    np.testing.assert_allclose(res.episode.action, ep.action[: res.steps])
    np.testing.assert_allclose(res.episode.timestamps, np.arange(res.steps) / env.control_hz)
    assert res.episode.meta["env"] == "ReachEnv" and "obs_names" not in res.episode.meta  # ReachEnv names none


def test_checkpoint_factory_runs_in_the_loop(tmp_path):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    save_checkpoint(tmp_path / "p.pt", pol)
    mem = local.LocalMemory()
    build_memory(pol, [make_episode(0, 0, 1)], mem, MemoryBuildConfig(bank="b", segment_len=16))
    rt = load_policy(str(tmp_path / "p.pt"), memory=mem, bank="b", delta=-1.0, lam=0.5, deadline_s=0.5)
    res = run_episode(ReachEnv(0, 1), rt, seed=3, max_steps=17)
    assert res.steps == 17 and res.episode.action.shape == (17, ACT_DIM)
    ta = pol.cfg.action_steps  # a new chunk every Ta steps
    assert [t["chunk"] for t in res.telemetry] == [i // ta for i in range(17)]
    assert all(t["memory_used"] for t in res.telemetry)
    assert len(res.telemetry[0]["gates"]) == 5  # strict JSON: arrays as lists
    assert res.episode.meta["telemetry"] == res.telemetry
    assert res.end is not None and res.end["feedback"] >= 1
    rt.close()
    off = load_policy(str(tmp_path / "p.pt"))
    assert not off.cfg.use_memory
    res = run_episode(ReachEnv(0, 1), off, seed=3, max_steps=9)
    assert res.telemetry[-1]["memory_status"] == "off"
