"""Memory-fused inference against a real skillmemo-memd on loopback, with fallbacks.

The server is frozen (SIGSTOP: it accepts nothing and answers nothing) and later stopped
(SIGTERM) in the middle of a run; the control loop must keep its pace, fall back to
policy-only gating (the very actions a memory-less policy produces with the same noise), and
use the memory again once the server answers.
"""

import logging
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("zenoh")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.fusion import fuse, memory_prior  # noqa: E402
from skillmemo.policy_client.memory import build_memory  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.policy_client.runtime import SkillMemoPolicy  # noqa: E402
from skillmemo.memory_server.process import free_port  # noqa: E402
from skillmemo.client.client import MemoryClient  # noqa: E402
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable  # noqa: E402

torch.set_num_threads(1)

CFG = {**TINY_MODEL, "horizon": 8, "action_steps": 4}
DEADLINE = 0.4  # generous: the suite may share two cores with other heavy jobs
# The client's own timeout.  A chunk that waited for its call instead of stopping at the deadline
# (the bug these tests guard against) takes CALL_TIMEOUT or more; one that stops at the deadline
# takes DEADLINE plus planning.  The gap between the two, not a speed, is what is asserted.
CALL_TIMEOUT = 2.5


def _ready(client, wait=10.0):
    """A new MemoryClient may answer MemoryUnavailable at once until Zenoh has the route."""
    t_end = time.monotonic() + wait
    while True:
        try:
            client.list_banks()
            return client
        except MemoryUnavailable:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)


def _chunks(rt, obs, n_chunks, ta=4):
    """Run n_chunks chunks; return per-chunk (actions (Ta, D), status, seconds of the planning step)."""
    out = []
    for c in range(n_chunks):
        acts, t_plan = [], 0.0
        for j in range(ta):
            t0 = time.perf_counter()
            acts.append(rt.act(obs[(c * ta + j) % len(obs)]))
            if j == 0:
                t_plan = time.perf_counter() - t0
        out.append((np.stack(acts), rt.telemetry()["memory_status"], t_plan, rt.telemetry()))
    return out


@pytest.mark.timeout(120)
def test_fused_inference_with_memd_and_fallback(memd):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    eps = make_episodes(2)
    client = _ready(memd.client(timeout=CALL_TIMEOUT))
    rep = build_memory(pol, eps, client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    assert len(rep.ids) == 20
    assert client.stats("fleet")["entries"] == 20

    e = eps[0]
    fc = dict(bank="fleet", delta=-1.0, lam=0.25, top_n=3, deadline_s=DEADLINE, seed=11, log_every_s=0.0)
    rt = SkillMemoPolicy(pol, client, FusionConfig(**fc))
    ref = SkillMemoPolicy(pol, None, FusionConfig(**fc))  # same noise, no memory
    rt.reset(e.task, e.task_tokens)
    ref.reset(e.task, e.task_tokens)
    try:
        # 1. server up: every chunk fused, exactly as the retrieval says
        up = _chunks(rt, e.obs, 3)
        base = _chunks(ref, e.obs, 3)
        assert [s for _, s, _, _ in up] == ["ok"] * 3, (rt.counters, memd.read_log()[-2000:])
        assert all(t["memory_used"] and t["reliable"] for *_, t in up)
        assert not np.array_equal(up[0][0], base[0][0])  # fused weights change the sample
        # the last chunk's gate equals the hand fusion of what the server returns for that query
        with torch.no_grad():
            win = np.stack([e.obs[7], e.obs[8]])
            h = pol.encode(torch.from_numpy(win[None]), torch.from_numpy(e.task_tokens[None]))
            g = pol.moe.gate(h).probs[0].numpy()
        [res] = client.retrieve("fleet", h[0].numpy(), 3, pol.feature_space(), -1.0)
        np.testing.assert_allclose(rt._chunk_gate, fuse(g, memory_prior(res.values, 8), 0.25), atol=1e-5)

        # 2. server frozen: late answers are dropped, no chunk waits past the deadline
        memd.freeze()
        try:
            frozen = _chunks(rt, e.obs, 4)
            base = _chunks(ref, e.obs, 4)
        finally:
            memd.thaw()
        statuses = [(s, round(t, 3)) for _, s, t, _ in frozen]
        assert {s for _, s, _, _ in frozen} <= {"late", "busy", "unavailable"}, statuses
        # the first frozen chunk ends at the deadline either way: the policy stops waiting ("late")
        # or the client's own call, given the same deadline, ends first ("unavailable")
        assert frozen[0][1] in ("late", "unavailable"), statuses
        assert max(t for _, _, t, _ in frozen) < CALL_TIMEOUT, statuses  # no chunk waited for its call
        for (a, *_), (b, *_) in zip(frozen, base):
            np.testing.assert_array_equal(a, b)  # policy-only gating, same actions as no memory
        assert all(not t["memory_used"] for *_, t in frozen)

        # 3. server back: the memory is used again
        time.sleep(1.2)  # let the client's in-flight call finish (memd answers its queue once thawed)
        back = _chunks(rt, e.obs, 3)
        _chunks(ref, e.obs, 3)
        assert back[-1][1] == "ok" and back[-1][3]["memory_used"], [s for _, s, _, _ in back]

        # 4. server stopped mid-run: fall back, never stall, and the episode end degrades quietly
        memd.stop()
        t0 = time.perf_counter()
        gone = _chunks(rt, e.obs, 3)
        base = _chunks(ref, e.obs, 3)
        statuses = [(s, round(t, 3)) for _, s, t, _ in gone]
        assert time.perf_counter() - t0 < 3 * CALL_TIMEOUT, statuses  # no chunk waited for its call
        assert {s for _, s, _, _ in gone} <= {"late", "busy", "unavailable"}, statuses
        for (a, *_), (b, *_) in zip(gone, base):
            np.testing.assert_array_equal(a, b)
        out = rt.end_episode(success=True)
        assert out["feedback"] is None and out["inserted"] == []
        assert rt.counters["ok"] >= 4 and rt.counters["late"] >= 1
    finally:
        rt.close()
        ref.close()


@pytest.mark.timeout(120)
def test_lifelong_two_robots_grow_one_memory(memd):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    eps = make_episodes(1)
    build_memory(pol, eps[:1], _ready(memd.client(timeout=2.0)), MemoryBuildConfig(bank="fleet", segment_len=8))
    robots = [
        SkillMemoPolicy(pol, _ready(memd.client(timeout=2.0)), FusionConfig(bank="fleet", delta=-1.0, robot_id=f"r{i}",
                                                                    insert_on_success=True, deadline_s=DEADLINE))
        for i in range(2)
    ]
    try:
        for rt, e in zip(robots, eps):
            rt.reset(e.task, e.task_tokens)
            for t in range(16):
                rt.act(e.obs[t])
            out = rt.end_episode(success=True)
            assert len(out["inserted"]) == 2 and out["feedback"] >= 1
        c = _ready(memd.client())
        ents = c.entries("fleet", limit=100)
        assert len(ents) == 5 + 4
        assert {x.provenance.robot_id for x in ents} == {"demo", "r0", "r1"}
        assert sum(x.successes for x in ents) >= 2
    finally:
        for rt in robots:
            rt.close()


LAG = 4.0  # the first answer's extra delay: far past the deadline, so waiting for it shows


class LaggingClient(MemoryClient):
    """A real MemoryClient to the real memd behind a link that delivers the first answers late:
    each retrieve waits ``lags.pop(0)`` seconds after memd answered (a congested network).  The
    client's own timeout cannot end such a call early, so a retrieval outlasts the deadline."""

    def __init__(self, endpoint, lags):
        super().__init__(endpoint, mode="peer", timeout=5.0)
        self.lags = list(lags)

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout=None):
        res = super().retrieve(bank, queries, top_n, feature_space, delta, timeout=None)
        time.sleep(self.lags.pop(0) if self.lags else 0.0)
        return res


@pytest.mark.timeout(120)
def test_reset_drops_a_retrieval_still_in_flight(memd):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    eps = make_episodes(1)
    build_memory(pol, eps[:1], _ready(memd.client()), MemoryBuildConfig(bank="fleet", segment_len=8))
    link = _ready(LaggingClient(memd.endpoint, lags=[LAG]))
    assert link.remote
    rt = SkillMemoPolicy(pol, link, FusionConfig(bank="fleet", delta=-1.0, deadline_s=DEADLINE, log_every_s=0.0))
    e = eps[0]
    try:
        rt.reset(e.task, e.task_tokens)
        rt.act(e.obs[0])
        assert rt.telemetry()["memory_status"] == "late"  # its answer is still on the way
        rt.reset(e.task, e.task_tokens)  # the episode ends right there
        t0 = time.perf_counter()
        rt.act(e.obs[0])
        tel = rt.telemetry()
        # the new episode queries afresh (not "busy" behind the last episode's late answer)
        assert tel["memory_status"] == "ok" and tel["memory_used"], (tel["memory_status"], rt.counters)
        assert time.perf_counter() - t0 < LAG - DEADLINE - 0.5  # it did not wait for the late answer (LAG after it was sent)
        assert rt.counters["busy"] == 0
    finally:
        rt.close()
        link.close()


@pytest.mark.timeout(120)
def test_bank_is_checked_when_the_remote_memory_answers(memd, caplog):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    client = _ready(memd.client())
    build_memory(pol, make_episodes(1)[:1], client, MemoryBuildConfig(bank="fleet", segment_len=8))
    with pytest.raises(MemoryRejected) as ei:
        SkillMemoPolicy(pol, client, FusionConfig(bank="fleeet"))
    assert ei.value.code == ErrorCode.UNKNOWN_BANK and "'fleeet'" in ei.value.message
    torch.manual_seed(1)
    other = EGTSPolicy(ModelConfig(**CFG)).eval()
    with pytest.raises(MemoryRejected) as ei:
        SkillMemoPolicy(other, client, FusionConfig(bank="fleet"))
    assert ei.value.code == ErrorCode.FEATURE_SPACE_MISMATCH
    # no memd answering yet (a robot started first): logged, created, and it falls back
    nobody = MemoryClient(f"tcp/127.0.0.1:{free_port()}", mode="client", timeout=0.2)
    with caplog.at_level(logging.WARNING, logger="skillmemo.policy_client.runtime"):
        rt = SkillMemoPolicy(pol, nobody, FusionConfig(bank="fleet", deadline_s=0.1), owns_memory=True)
    assert any("not reachable yet" in r.getMessage() for r in caplog.records)
    e = make_episodes(1)[0]
    rt.reset(e.task, e.task_tokens)
    rt.act(e.obs[0])
    assert rt.telemetry()["memory_status"] in ("unavailable", "late")
    rt.close()


@pytest.mark.timeout(120)
def test_prefetch_fuses_the_last_chunks_answer_and_never_waits(memd):
    """FusionConfig.prefetch: chunk c fuses the answer to chunk c-1's query, aligned Ta steps on
    (the same hand fusion, with later_offset), and an answer that is not in yet is "late" at once:
    the chunk runs on the policy's own gate, the actions a memory-less policy samples."""
    from skillmemo.policy_client.fusion import later_offset

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    eps = make_episodes(2)
    client = _ready(memd.client(timeout=CALL_TIMEOUT))
    build_memory(pol, eps, client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    e = eps[0]
    fc = dict(bank="fleet", delta=-1.0, lam=0.25, top_n=3, deadline_s=DEADLINE, seed=11, log_every_s=0.0)
    rt = SkillMemoPolicy(pol, client, FusionConfig(**fc, prefetch=True))
    ref = SkillMemoPolicy(pol, None, FusionConfig(**fc))  # same noise, no memory
    rt.reset(e.task, e.task_tokens)
    ref.reset(e.task, e.task_tokens)

    def answered():  # the query the last chunk sent has its answer (waited for here, not by the chunk)
        assert rt._sent is not None
        rt._sent.result(timeout=30)

    try:
        first = _chunks(rt, e.obs, 2)  # chunk 0 waits for its own answer; chunk 1 fuses chunk 0's
        _chunks(ref, e.obs, 2)
        assert [s for _, s, _, _ in first] == ["ok", "ok"], rt.counters
        answered()
        [(acts, status, _, tel)] = _chunks(rt, e.obs[8:], 1)  # chunk 2: fuses chunk 1's answer
        _chunks(ref, e.obs[8:], 1)
        assert status == "ok" and tel["memory_used"]
        with torch.no_grad():
            win = np.stack([e.obs[3], e.obs[4]])  # chunk 1's window: its query
            h1 = pol.encode(torch.from_numpy(win[None]), torch.from_numpy(e.task_tokens[None]))
            win = np.stack([e.obs[7], e.obs[8]])  # chunk 2's own gate
            h2 = pol.encode(torch.from_numpy(win[None]), torch.from_numpy(e.task_tokens[None]))
            g2 = pol.moe.gate(h2).probs[0].numpy()
        [res] = client.retrieve("fleet", h1[0].numpy(), 3, pol.feature_space(), -1.0)
        off = later_offset(0, 8, 8, 4, "resample")
        assert off == 4
        np.testing.assert_allclose(rt._chunk_gate, fuse(g2, memory_prior(res.values, 8, "resample", off), 0.25), atol=1e-5)
        assert tel["retrieved_ids"] == [int(i) for i in res.ids]

        answered()
        memd.freeze()  # chunk 3 fuses chunk 2's answer (in); its own query is never answered
        try:
            [(_, s3, _, _)] = _chunks(rt, e.obs[12:], 1)
            _chunks(ref, e.obs[12:], 1)
            [(a4, s4, _, t4)] = _chunks(rt, e.obs[16:], 1)  # chunk 3's answer is not in: late, no wait
            [(b4, *_)] = _chunks(ref, e.obs[16:], 1)
        finally:
            memd.thaw()
        # late, or on a machine so loaded that the call's own 0.4 s timeout ran out first, unavailable
        assert s3 == "ok" and s4 in ("late", "unavailable") and not t4["memory_used"]
        np.testing.assert_array_equal(a4, b4)  # policy-only gating: the memory-less actions
        assert rt.counters["late"] + rt.counters["unavailable"] == 1
    finally:
        rt.close()
        ref.close()


def test_later_offset_moves_the_alignment_by_the_executed_steps():
    from skillmemo.policy_client.fusion import later_offset

    assert later_offset(0, 16, 16, 4, "resample") == 4  # L = H: one segment step per chunk step
    assert later_offset(0, 16, 16, 4, "index") == 4
    assert later_offset(0, 8, 16, 4, "resample") == 2  # L = H / 2: stretched, 4 * 7 / 15 rounded
    assert later_offset(14, 16, 16, 4, "index") == 15  # never past the segment's last step
    assert later_offset(3, 16, 1, 4, "resample") == 7
