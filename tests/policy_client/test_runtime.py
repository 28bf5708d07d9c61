"""Runtime policy against the in-process LocalMemory: exact fusion, fallbacks, lifelong use."""

import threading

import numpy as np
import pytest

torch = pytest.importorskip("torch")
local = pytest.importorskip("skillmemo.memory_server.local")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.fusion import fuse, memory_prior  # noqa: E402
from skillmemo.policy_client.memory import bank_schema, build_memory  # noqa: E402
from skillmemo.policy_client.model import ChunkPlan, EGTSPolicy  # noqa: E402
from skillmemo.policy_client.moe import combine_weights  # noqa: E402
from skillmemo.protocol.errors import ErrorCode, MemoryRejected  # noqa: E402
from skillmemo.protocol.schema import Provenance  # noqa: E402

torch.set_num_threads(1)

CFG = {**TINY_MODEL, "horizon": 8, "action_steps": 4}


def _policy(seed=0):
    torch.manual_seed(seed)
    return EGTSPolicy(ModelConfig(**CFG)).eval()


def _own(pol, obs_win, tok):
    with torch.no_grad():
        h = pol.encode(torch.from_numpy(obs_win[None]), torch.from_numpy(tok[None]))
        return h, pol.moe.gate(h)


def test_fused_chunk_is_exact():
    pol = _policy()
    mem = local.LocalMemory()
    schema = mem.create_bank(bank_schema(pol, MemoryBuildConfig(bank="b", segment_len=4)))
    e = make_episodes(1)[0]
    h, gate = _own(pol, np.stack([e.obs[0], e.obs[0]]), e.task_tokens)
    # two entries right at the query, with hand-made gating profiles (L=4 != H=8: resampled)
    v = np.zeros((2, 4, 5), np.float32)
    v[0, :, 4] = 1.0
    v[1, :, 3] = 1.0
    v[1, 3] = [0.2, 0.2, 0.2, 0.2, 0.2]
    q = h[0].numpy()
    mem.insert("b", np.stack([q, q * 1.01]), v, [Provenance("r")] * 2, schema.feature_space)
    mem.insert("b", -q, np.full((4, 5), 0.2, np.float32), Provenance("r"), schema.feature_space)  # far away

    rt = SkillMemoPolicyT(pol, mem, FusionConfig(bank="b", lam=0.3, top_n=2, deadline_s=0.5, seed=7))
    rt.reset(e.task, e.task_tokens)
    a0 = rt.act(e.obs[0])
    tel = rt.telemetry()
    assert tel["memory_used"] and tel["reliable"] and tel["memory_status"] == "ok"
    assert tel["retrieved_ids"] == [1, 2] and tel["fused_ids"] == [1, 2]  # the two entries at the query
    assert tel["similarity"] == pytest.approx(1.0, abs=1e-5)
    prior = memory_prior(v, 8)  # (H, N)
    # by hand, step 7 of the chunk sits at t' = 3 of the segments
    np.testing.assert_allclose(prior[7], 0.5 * v[0, 3] + 0.5 * v[1, 3], atol=1e-6)
    want = fuse(gate.probs[0].numpy(), prior, 0.3)
    np.testing.assert_allclose(rt._chunk_gate, want, atol=1e-6)
    np.testing.assert_allclose(tel["gates"], want[0], atol=1e-6)
    np.testing.assert_allclose(tel["policy_gates"], gate.probs[0, 0].numpy(), atol=1e-6)
    w = combine_weights(torch.from_numpy(want), 2).numpy()
    np.testing.assert_allclose(rt._chunk_weights, w, atol=1e-6)
    assert (w[:, 4] > 0).all()  # memory steered routing onto expert 4
    # the actions are the DDIM sample with exactly these weights and the same noise
    with torch.no_grad():
        plan = ChunkPlan(h=h, cond=h, gate=gate)
        ref = pol.sample(plan, torch.from_numpy(w)[None], torch.Generator().manual_seed(rt._episode_seed(e.obs[0])))[0].numpy()
    np.testing.assert_allclose(a0, ref[0], atol=1e-6)
    for j in range(1, 4):
        np.testing.assert_allclose(rt.act(e.obs[j]), ref[j], atol=1e-6)
        assert rt.telemetry()["step_in_chunk"] == j
        np.testing.assert_allclose(rt.telemetry()["gates"], want[j], atol=1e-6)
    rt.act(e.obs[4])
    assert rt.telemetry()["chunk"] == 1 and rt.counters["ok"] == 2
    # lifelong: feedback reaches the entries used
    out = rt.end_episode(success=True)
    assert out["feedback"] == 2 and out["inserted"] == []
    info = {i.id: i for i in mem.entries("b")}
    assert info[1].successes == 1 and info[3].successes == 0
    rt.close()


from skillmemo.policy_client.runtime import SkillMemoPolicy as SkillMemoPolicyT  # noqa: E402


def _run(rt, e, steps):
    rt.reset(e.task, e.task_tokens)
    return np.stack([rt.act(e.obs[t]) for t in range(steps)])


def test_unreliable_and_off_fall_back_to_policy_gating():
    pol = _policy()
    mem = local.LocalMemory()
    eps = make_episodes(1)
    build_memory(pol, eps, mem, MemoryBuildConfig(bank="b", segment_len=8))
    e = eps[0]
    off = _run(SkillMemoPolicyT(pol, None, FusionConfig(seed=3)), e, 12)
    rt = SkillMemoPolicyT(pol, mem, FusionConfig(bank="b", delta=1.0, lam=0.0, seed=3, deadline_s=0.5))
    unrel = _run(rt, e, 12)
    assert rt.counters["unreliable"] == 3 and not rt.telemetry()["memory_used"]
    tel = rt.telemetry()
    assert len(tel["retrieved_ids"]) == 4 and tel["fused_ids"] == []  # retrieved, not fused
    np.testing.assert_array_equal(unrel, off)  # policy-only gating, same noise -> same actions
    rt2 = SkillMemoPolicyT(pol, mem, FusionConfig(bank="b", delta=-1.0, lam=0.0, seed=3, deadline_s=0.5))
    fused = _run(rt2, e, 12)
    assert rt2.counters["ok"] == 3 and not np.allclose(fused, off)
    for r in (rt, rt2):
        r.close()


def test_wrong_bank_or_checkpoint_is_refused_when_the_policy_is_created():
    mem = local.LocalMemory()
    eps = make_episodes(1)
    build_memory(_policy(0), eps, mem, MemoryBuildConfig(bank="b", segment_len=8))
    with pytest.raises(MemoryRejected) as ei:
        SkillMemoPolicyT(_policy(0), mem, FusionConfig(bank="nope"))
    assert ei.value.code == ErrorCode.UNKNOWN_BANK and "'nope'" in ei.value.message and "['b']" in ei.value.message
    with pytest.raises(MemoryRejected) as ei:
        SkillMemoPolicyT(_policy(1), mem, FusionConfig(bank="b"))  # another checkpoint: another feature space
    assert ei.value.code == ErrorCode.FEATURE_SPACE_MISMATCH
    assert _policy(0).feature_space() in ei.value.message and _policy(1).feature_space() in ei.value.message
    # memory off: nothing to check, and the policy still runs
    rt = SkillMemoPolicyT(_policy(1), mem, FusionConfig(bank="nope", use_memory=False))
    _run(rt, eps[0], 4)
    assert rt.counters["off"] == 1
    assert mem.stats("b")["retrievals"] == 0  # nothing reached the bank


def test_in_process_memory_is_called_inline_without_a_worker_thread():
    pol = _policy()
    mem = local.LocalMemory()
    assert mem.remote is False
    eps = make_episodes(1)
    build_memory(pol, eps, mem, MemoryBuildConfig(bank="b", segment_len=8))
    before = set(threading.enumerate())
    rt = SkillMemoPolicyT(pol, mem, FusionConfig(bank="b", delta=-1.0, deadline_s=0.5))
    _run(rt, eps[0], 12)
    assert rt.counters["ok"] == 3 and len(rt.latencies_s) == 3
    assert not [t.name for t in set(threading.enumerate()) - before if t.name.startswith("skillmemo-retrieve")]
    rt.close()


def test_predict_action_chunk_plans_without_touching_the_act_queue():
    pol = _policy()
    mem = local.LocalMemory()
    eps = make_episodes(1)
    build_memory(pol, eps, mem, MemoryBuildConfig(bank="b", segment_len=8))
    e = eps[0]
    fc = FusionConfig(bank="b", delta=-1.0, seed=4)
    ref = SkillMemoPolicyT(pol, mem, fc)
    want = _run(ref, e, 8)  # (8, D_act): chunks 0 and 1
    # a fresh episode's first predicted chunk is the chunk act() would execute
    rt = SkillMemoPolicyT(pol, mem, fc)
    rt.reset(e.task, e.task_tokens)
    chunk = rt.predict_action_chunk(e.obs[0])
    assert chunk.shape == (4, pol.cfg.action_dim)
    np.testing.assert_array_equal(chunk, want[:4])
    assert rt.counters["ok"] == 1 and rt.telemetry()["chunk"] == -1  # planned, nothing executed yet
    # in the middle of a chunk: act() goes on with its queued actions and its telemetry
    rt.reset(e.task, e.task_tokens)
    np.testing.assert_array_equal(rt.act(e.obs[0]), want[0])
    gates = rt.telemetry()["gates"]
    other = rt.predict_action_chunk(e.obs[5])
    assert other.shape == (4, pol.cfg.action_dim) and not np.array_equal(other, want[:4])
    np.testing.assert_array_equal(rt.act(e.obs[1]), want[1])
    tel = rt.telemetry()
    assert (tel["chunk"], tel["step_in_chunk"]) == (0, 1)
    np.testing.assert_array_equal(tel["gates"], rt._chunk_gate[1])
    assert np.array_equal(gates, rt._chunk_gate[0])
    for r in (ref, rt):
        r.close()


def test_load_policy_opens_a_memory_spec(tmp_path):
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.runtime import load_policy

    pol = _policy()
    save_checkpoint(tmp_path / "p.pt", pol, None, ["t"])
    with local.LocalMemory(tmp_path / "bank") as mem:
        build_memory(pol, make_episodes(1), mem, MemoryBuildConfig(bank="b", segment_len=8))
    rt = load_policy(str(tmp_path / "p.pt"), memory=f"local:{tmp_path / 'bank'}", bank="b", delta=-1.0)
    assert rt.owns_memory and rt.memory.stats("b")["entries"] == 10
    e = make_episodes(1)[0]
    _run(rt, e, 4)
    assert rt.counters["ok"] == 1
    rt.close()  # releases the data directory's lock
    with local.LocalMemory(tmp_path / "bank") as mem:
        assert mem.stats("b")["retrievals"] == 1
    # the fusion as one typed object (or its dict), keyword fields on top of it
    from skillmemo.policy_client.config import FusionConfig

    fc = FusionConfig(bank="b", lam=0.25, delta=-1.0, top_n=2)
    for given in (fc, fc.to_dict()):
        rt = load_policy(str(tmp_path / "p.pt"), memory=f"local:{tmp_path / 'bank'}", fusion=given, top_n=3)
        assert rt.cfg == FusionConfig(bank="b", lam=0.25, delta=-1.0, top_n=3)
        rt.close()
    with pytest.raises(ValueError, match="FusionConfig.lam=2"):
        load_policy(str(tmp_path / "p.pt"), fusion={"lam": 2})
    with pytest.raises(ValueError, match="unknown fields"):
        load_policy(str(tmp_path / "p.pt"), fusion={"lamda": 0.5})
    with pytest.raises(ValueError, match="not both"):
        load_policy(str(tmp_path / "p.pt"), memory="local", connect="tcp/127.0.0.1:7447")
    with pytest.raises(ValueError, match="memory spec 'nowhere'"):
        load_policy(str(tmp_path / "p.pt"), memory="nowhere")


def test_lifelong_insert_after_success():
    pol = _policy()
    mem = local.LocalMemory()
    eps = make_episodes(1)
    rep = build_memory(pol, eps[:1], mem, MemoryBuildConfig(bank="b", segment_len=8))
    n0 = mem.stats("b")["entries"]
    rt = SkillMemoPolicyT(pol, mem, FusionConfig(bank="b", delta=-1.0, insert_on_success=True, robot_id="r7", deadline_s=0.5))
    e = eps[1]
    _run(rt, e, 20)
    out = rt.end_episode(success=True)
    assert len(out["inserted"]) == 2  # 20 executed steps, L = 8
    assert mem.stats("b")["entries"] == n0 + 2
    ent = mem.entry("b", out["inserted"][0])
    assert ent.provenance.robot_id == "r7" and ent.provenance.task == e.task
    # failure: no insert, outcome reported as a failure
    _run(rt, e, 8)
    out = rt.end_episode(success=False)
    assert out["inserted"] == [] and out["feedback"] >= 1
    assert sum(i.outcome_failures for i in mem.entries("b")) >= 1
    assert len(rep.ids) == 5
    rt.close()


def test_episode_noise_does_not_depend_on_episode_order():
    pol = _policy()
    eps = make_episodes(1)
    a, b = eps[0], eps[1]
    r1 = SkillMemoPolicyT(pol, None, FusionConfig(seed=5))
    r2 = SkillMemoPolicyT(pol, None, FusionConfig(seed=5))
    first = _run(r1, a, 8)
    _run(r2, b, 8)  # another episode before it
    np.testing.assert_array_equal(_run(r2, a, 8), first)
    np.testing.assert_array_equal(_run(r1, a, 8), first)  # and again in the same process
    r3 = SkillMemoPolicyT(pol, None, FusionConfig(seed=6))
    assert not np.array_equal(_run(r3, a, 8), first)
