"""zenoh's low-latency transport (``--low-latency``): messages held under its limit on both sides.

The transport does not fragment, so an oversized message would break the link.  These tests run
a real memd with ``--low-latency`` and real low-latency MemoryClients on loopback: an oversized
request is refused before it is sent and the link keeps working; replies that would be too
large are cut (entries pages) or refused (``payload_too_large``), never sent.
"""

import json
import time

import numpy as np
import pytest

from skillmemo.memory_server.bank_io import export_bank, import_bank
from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol import codec, limits, wire
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.schema import BankSchema, Provenance
from skillmemo.client.session import ZenohArgs, add_zenoh_args, message_limit, zenoh_args_from

D, N, L = 16, 5, 4
LIMIT = limits.LOW_LATENCY_MAX_PAYLOAD_BYTES


def values(b):
    return np.full((b, L, N), 1.0 / N, np.float32)


@pytest.fixture(scope="module")
def ll_memd(tmp_path_factory):
    with MemdProcess(tmp_path_factory.mktemp("ll") / "memd", extra_args=("--low-latency",)).start() as memd:
        yield memd


# Shared memory off on the client, as for a robot on another host: on one host zenoh moves
# payloads of 3 KB and more through shared memory, which hides the in-band limit (sometimes).
NO_SHM = "{transport: {shared_memory: {enabled: false}}, scouting: {multicast: {enabled: false}}}"


def ll_client(memd, timeout=5.0):
    cfg = memd.data_dir.with_name("no-shm.json5")
    cfg.write_text(NO_SHM)
    return MemoryClient(zenoh_args=ZenohArgs(mode="peer", connect=[memd.endpoint], low_latency=True, config=str(cfg)),
                        timeout=timeout)


@pytest.fixture
def bank(ll_memd, request):
    name = f"b{abs(hash(request.node.name)) % 10**8}"
    c = ll_client(ll_memd)
    c.create_bank(BankSchema(name, D, N, L, "fs", capacity=5000))
    rng = np.random.default_rng(0)
    c.insert(name, rng.normal(size=(50, D)), rng.dirichlet(np.ones(N), size=(50, L)), Provenance("r"), "fs")
    yield c, name
    c.close()


# ---------------------------------------------------------------------- settings
def test_low_latency_config_keys_and_limit():
    conf = ZenohArgs(low_latency=True).to_config()
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("transport/unicast/qos/enabled")) is False  # zenoh requires QoS off with it
    assert message_limit(conf) == LIMIT == ZenohArgs(low_latency=True).max_message_bytes()
    plain = ZenohArgs().to_config()
    assert json.loads(plain.get_json("transport/unicast/lowlatency")) is False
    assert message_limit(plain) == limits.MAX_PAYLOAD_BYTES


def test_config_file_low_latency_and_small_batch_lower_the_limit(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{transport: {unicast: {lowlatency: true, qos: {enabled: false}}, link: {tx: {batch_size: 32768}}}}')
    assert ZenohArgs(config=str(f)).max_message_bytes() == 32768 - limits.LOW_LATENCY_HEADROOM_BYTES


def test_low_latency_flag_and_bad_value():
    import argparse

    ap = argparse.ArgumentParser()
    add_zenoh_args(ap, default_mode="client", default_connect=["tcp/127.0.0.1:7447"])
    assert zenoh_args_from(ap.parse_args(["--low-latency"])).low_latency is True
    assert zenoh_args_from(ap.parse_args([])).low_latency is False
    with pytest.raises(ValueError, match="low_latency='yes'"):
        ZenohArgs(low_latency="yes")
    with pytest.raises(ValueError, match="max_message_bytes=0"):
        MemoryClient(session=object(), max_message_bytes=0)


# ---------------------------------------------------------------------- requests
def test_an_insert_over_the_limit_is_split_and_the_link_survives(bank):
    """An insert several times the low-latency limit goes as several requests that each fit
    (client/transport.py): every entry lands, ids in row order, and the link keeps working."""
    c, name = bank
    assert c.max_message_bytes == LIMIT
    before = c.stats(name)["entries"]
    n = 600  # ~600 x (64 B key + 80 B value + provenance): several times the limit
    rng = np.random.default_rng(1)
    k = rng.normal(size=(n, D)).astype(np.float32)
    msgs = c.transport.insert_requests(k, values(n), Provenance("r"), "fs", "ll-1", lambda: BankSchema(name, D, N, L, "fs", capacity=5000))
    assert len(msgs) > 1 and all(c.transport.size_of(m) <= LIMIT for m in msgs)
    ids = c.insert(name, k, values(n), Provenance("r"), "fs", request_id="ll-1")
    assert len(ids) == n == len(set(ids)) and c.stats(name)["entries"] == before + n
    got = {e.id: e.key for e in _all(c, name) if e.id in set(ids)}
    np.testing.assert_array_equal(np.stack([got[i] for i in ids]), k)  # ids in row order
    [r] = c.retrieve(name, np.ones(D), 4, "fs", delta=-1, timeout=5.0)  # answered (a dead link answers nothing)
    assert r.reliable and len(r.ids) == 4


def test_one_entry_larger_than_the_limit_is_refused_before_sending(ll_memd):
    """An entry that alone does not fit cannot be split: refused at once, naming size and limit."""
    c = ll_client(ll_memd)
    big_l, big_n = 64, 200  # one value is 64 x 200 float32 = 51 KB, above the 40 KB limit
    c.create_bank(BankSchema("wide", D, big_n, big_l, "fs", capacity=100), exist_ok=True)
    t = time.monotonic()
    with pytest.raises(MemoryRejected) as ei:
        c.insert("wide", np.ones((3, D)), np.full((3, big_l, big_n), 1.0 / big_n, np.float32), Provenance("r"), "fs")
    # refused at once, not after the 5 s timeout: 2.5 s leaves any load room and still tells them apart
    assert time.monotonic() - t < 2.5
    err = ei.value
    assert err.code is ErrorCode.PAYLOAD_TOO_LARGE
    size = int(err.message.split("request of ")[1].split(" bytes")[0])
    assert size > LIMIT and str(LIMIT) in err.message  # names the size and the limit
    assert c.stats("wide")["entries"] == 0
    c.close()


def test_without_the_guard_zenoh_drops_the_oversized_message(tmp_path):
    """Why the guard exists: the same insert sent anyway gets no reply at all (the link drops
    it, with every query in flight), so the caller waits for its whole deadline."""
    with MemdProcess(tmp_path / "memd", extra_args=("--low-latency",)).start() as memd:
        c = ll_client(memd, timeout=1.0)
        c.create_bank(BankSchema("b", D, N, L, "fs", capacity=5000))
        c.max_message_bytes = limits.MAX_PAYLOAD_BYTES  # the guard off
        n = 600
        t = time.monotonic()
        with pytest.raises(MemoryUnavailable):
            c.insert("b", np.random.default_rng(5).normal(size=(n, D)), values(n), Provenance("r"), "fs")
        assert time.monotonic() - t >= 0.9
        c.close()


def test_ordinary_client_of_a_low_latency_memd_is_not_limited(ll_memd, bank):
    # the transport is negotiated per link: low latency only when both ends ask for it
    _, name = bank
    c = ll_memd.client()
    assert c.max_message_bytes == limits.MAX_PAYLOAD_BYTES
    n = 2000
    assert len(c.insert(name, np.random.default_rng(2).normal(size=(n, D)), values(n), Provenance("r"), "fs")) == n


# ---------------------------------------------------------------------- replies
def test_a_retrieval_whose_reply_would_not_fit_is_split(bank):
    """The client splits a batch whose reply would pass the limit and joins the results in order."""
    c, name = bank
    q = np.random.default_rng(3).normal(size=(200, D))  # request 13 KB; reply ~200 x 8 x (L x N) floats = 130 KB
    before = c.stats(name)["retrievals"]
    whole = c.retrieve(name, q, 8, "fs", delta=-1)
    parts = [r for a in range(0, 200, 20) for r in c.retrieve(name, q[a:a + 20], 8, "fs", delta=-1)]  # batches that fit
    assert len(whole) == 200 and all(r.reliable for r in whole)
    for a, b in zip(whole, parts):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.values, b.values)
    assert c.stats(name)["retrievals"] == before + 400


def test_reply_too_large_is_refused_by_memd_and_the_link_survives(bank):
    """The same retrieval sent as one request anyway (bypassing the client's split): memd
    refuses the reply it cannot send, and the link keeps working."""
    c, name = bank
    q = np.random.default_rng(3).normal(size=(200, D))
    msg = wire.retrieve_request(q, 8, "fs", -1.0)
    with pytest.raises(MemoryRejected) as ei:
        c.transport.call(f"skillmemo/v1/{name}/retrieve", msg, wire.RetrieveReply, 5.0)
    assert ei.value.code is ErrorCode.PAYLOAD_TOO_LARGE
    assert str(LIMIT) in ei.value.message and "fewer queries" in ei.value.message
    before = c.stats(name)["retrievals"]
    rs = c.retrieve(name, q[:20], 8, "fs", delta=-1)  # a batch that fits
    assert len(rs) == 20 and all(r.reliable for r in rs)
    assert c.stats(name)["retrievals"] == before + 20


def test_entries_pages_are_cut_to_fit_and_export_import_round_trip(bank, tmp_path):
    c, name = bank
    rng = np.random.default_rng(4)
    for _ in range(2):  # (150 entries fit one low-latency request)
        c.insert(name, rng.normal(size=(150, D)), rng.dirichlet(np.ones(N), size=(150, L)), Provenance("r"), "fs")
    total = c.stats(name)["entries"]
    page = c.entries(name, 0, 1000, with_arrays=True)
    assert 1 < len(page) < total  # a shorter page, not an error
    assert len(codec.encode({"entries": [e.to_wire() for e in page]})) <= LIMIT
    assert [e.id for e in page] == sorted(e.id for e in page)
    assert len(c.entries(name, 0, 200)) == 200  # a page that fits is not cut
    out = tmp_path / "b.mcap"
    assert export_bank(c, name, out) == total
    schema, ids = import_bank(c, out, rename=name + "copy")
    assert len(ids) == total
    a = {e.provenance.created: e.key.tobytes() for e in _all(c, name)}
    b = {e.provenance.created: e.key.tobytes() for e in _all(c, name + "copy")}
    assert a == b


def _all(c, name):
    out, off = [], 0
    while page := c.entries(name, off, 1000, with_arrays=True):
        out += page
        off += len(page)
    return out


# ---------------------------------------------------------------------- versions
def test_a_v1_message_on_the_v1_keys_gets_bad_version(ll_memd, bank):
    """The key prefix stays skillmemo/v1 (the key layout did not change) so that an old client
    still reaches memd and is told to upgrade, instead of timing out (see protocol/keys.py)."""
    import msgpack

    from skillmemo.protocol import keys, wire

    _, name = bank
    key = f"skillmemo/v1/{name}/retrieve"
    assert keys.PREFIX == "skillmemo/v1" and keys.bank_key(name, "retrieve") == key and wire.SCHEMA_VERSION == 2
    old = msgpack.packb({"v": 1, "q": msgpack.ExtType(1, msgpack.packb(["<f4", [D], b"\x00" * 4 * D])), "top_n": 4,
                         "feature_space": "fs"})
    s = ZenohArgs(mode="peer", connect=[ll_memd.endpoint]).open()
    try:
        deadline, reply = time.monotonic() + 5, None
        while reply is None and time.monotonic() < deadline:
            reply = next(iter(s.get(key, payload=old, timeout=2)), None)
    finally:
        s.close()
    assert reply is not None and reply.err is not None
    err = wire.decode_error(reply.err.payload.to_bytes())
    assert err.code is ErrorCode.BAD_VERSION and "v2" in err.message and "1" in err.message
