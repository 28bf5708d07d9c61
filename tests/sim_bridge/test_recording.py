"""MCAP episode files (protocol/episodes.py): exact round trip, directories, bad files, demo collection."""

import json

import numpy as np
import pytest

from skillmemo.protocol.episodes import (
    EPISODE_TOPIC,
    STEP_TOPIC,
    Episode,
    EpisodeFormatError,
    EpisodeWriter,
    read_episodes,
    write_episodes,
)


def _ep(T, seed, success=True, eid=None):
    rng = np.random.default_rng(seed)
    return Episode(
        obs=rng.normal(size=(T, 62)).astype(np.float32),
        action=rng.uniform(-1, 1, (T, 5)).astype(np.float32),
        task="put lemon in bowl",
        task_tokens=np.array([1, 0]),
        success=success,
        timestamps=np.arange(T) / 10.0,
        episode_id=eid or f"ep{seed}",
        meta={"seed": seed, "telemetry": [{"gates": [0.5, 0.5]}] * T, "np": np.float32(0.25)},
    )


def _same(a: Episode, b: Episode):
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    np.testing.assert_array_equal(a.task_tokens, b.task_tokens)
    assert (a.task, a.success, a.episode_id) == (b.task, b.success, b.episode_id)
    assert b.obs.dtype == np.float32 and b.task_tokens.dtype == np.int64


def test_round_trip_is_exact(tmp_path):
    eps = [_ep(30, 1), _ep(1, 2, success=False), _ep(57, 3)]
    assert write_episodes(tmp_path / "a.mcap", eps) == 3
    back = read_episodes(tmp_path / "a.mcap")
    assert len(back) == 3
    for a, b in zip(eps, back):
        _same(a, b)
    assert back[0].meta["seed"] == 1 and back[0].meta["np"] == 0.25 and len(back[0].meta["telemetry"]) == 30


def test_schemas_channels_and_log_times(tmp_path):
    from mcap.reader import make_reader

    write_episodes(tmp_path / "a.mcap", [_ep(5, 1), _ep(4, 2)])
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {EPISODE_TOPIC, STEP_TOPIC}
        for c in topics.values():
            assert c.message_encoding == "json"
            assert summary.schemas[c.schema_id].encoding == "jsonschema"
            json.loads(summary.schemas[c.schema_id].data)
        assert summary.statistics.message_count == 2 + 9
        times = [m.log_time for _s, c, m in reader.iter_messages(topics=[STEP_TOPIC], log_time_order=False)]
    assert times == sorted(times)  # one monotonic timeline across the episodes
    assert times[1] - times[0] == 100_000_000  # 0.1 s per step at 10 Hz


def test_directory_of_files(tmp_path):
    write_episodes(tmp_path / "b.mcap", [_ep(3, 2)])
    write_episodes(tmp_path / "a.mcap", [_ep(3, 1)])
    (tmp_path / "notes.json").write_text("{}")
    back = read_episodes(tmp_path)
    assert [e.episode_id for e in back] == ["ep1", "ep2"]  # sorted by file name


def test_garbage_truncated_and_empty_files_raise_clearly(tmp_path):
    (tmp_path / "g.mcap").write_bytes(b"\x89MCAP0\r\n" + b"nonsense" * 50)
    with pytest.raises(EpisodeFormatError, match="g.mcap"):
        read_episodes(tmp_path / "g.mcap")
    (tmp_path / "r.mcap").write_bytes(b"random bytes")
    with pytest.raises(EpisodeFormatError, match="r.mcap"):
        read_episodes(tmp_path / "r.mcap")
    write_episodes(tmp_path / "t.mcap", [_ep(40, 1), _ep(40, 2)])
    data = (tmp_path / "t.mcap").read_bytes()
    for cut in (len(data) // 3, len(data) - 10):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        with pytest.raises(EpisodeFormatError, match="cut.mcap"):
            read_episodes(tmp_path / "cut.mcap")
    with EpisodeWriter(tmp_path / "empty.mcap"):
        pass
    with pytest.raises(EpisodeFormatError, match="no /skillmemo/episode"):
        read_episodes(tmp_path / "empty.mcap")
    (tmp_path / "nothing_here").mkdir()
    with pytest.raises(EpisodeFormatError, match="no .mcap"):
        read_episodes(tmp_path / "nothing_here")
    with pytest.raises(FileNotFoundError):
        read_episodes(tmp_path / "missing.mcap")


def test_missing_steps_detected(tmp_path):
    from mcap.writer import Writer

    with open(tmp_path / "m.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        hc = w.register_channel(EPISODE_TOPIC, "json", sid)
        sc = w.register_channel(STEP_TOPIC, "json", sid)
        hdr = {"format": "skillmemo.episode", "version": 1, "index": 0, "episode_id": "e", "task": "t",
               "task_tokens": [0, 0], "success": True, "length": 3, "obs_dim": 1, "action_dim": 1}
        w.add_message(hc, 0, json.dumps(hdr).encode(), 0)
        w.add_message(sc, 1, json.dumps({"index": 0, "step": 0, "t": 0.0, "obs": [1.0], "action": [0.0]}).encode(), 1)
        w.finish()
    with pytest.raises(EpisodeFormatError, match="has 1 steps, header says 3"):
        read_episodes(tmp_path / "m.mcap")


def test_collected_demos_load_into_the_policy_dataset(tmp_path):
    pytest.importorskip("pybullet")
    from skillmemo.sim_bridge.collect import collect_demos
    from skillmemo.sim_bridge.env import OBS_DIM

    stats = collect_demos(["strawberry->bowl", "lemon->plate"], 2, tmp_path, progress=False)
    assert stats.kept == {"strawberry->bowl": 2, "lemon->plate": 2}
    eps = read_episodes(tmp_path)
    assert len(eps) == 4 and all(e.success for e in eps)
    assert {e.task for e in eps} == {"put strawberry in bowl", "put lemon on plate"}
    for e in eps:
        assert e.obs.shape[1] == OBS_DIM and e.action.shape[1] == 5
        assert e.meta["seed"] < 1_000_000 and e.meta["obs_names"][0] == "ee_x"
        np.testing.assert_allclose(np.diff(e.timestamps), 0.1)
    try:
        from skillmemo.policy_client.dataset import EpisodeDataset
    except ImportError:
        pytest.skip("policy_client dataset not importable")
    ds = EpisodeDataset(tmp_path)
    assert ds.obs_dim == OBS_DIM and ds.action_dim == 5 and len(ds) == sum(len(e) for e in eps)


def test_noisy_collection_reproducible_per_task_and_seed(tmp_path):
    pytest.importorskip("pybullet")
    from skillmemo.sim_bridge.collect import collect_demos

    collect_demos(["corn->plate", "lemon->table"], 1, tmp_path / "a", noise=0.2, progress=False)
    collect_demos(["lemon->table"], 1, tmp_path / "b", noise=0.2, progress=False)
    (a,) = read_episodes(tmp_path / "a" / "lemon-table.mcap")
    (b,) = read_episodes(tmp_path / "b" / "lemon-table.mcap")
    np.testing.assert_array_equal(a.action, b.action)  # the same demo whatever was collected before
    assert a.meta["expert_noise"] == 0.2


def test_parallel_collection_gives_the_same_files(tmp_path):
    pytest.importorskip("pybullet")
    from skillmemo.sim_bridge.collect import collect_demos

    tasks = ["strawberry->table", "butter->bowl"]
    collect_demos(tasks, 2, tmp_path / "s", noise=0.1, progress=False)
    st = collect_demos(tasks, 2, tmp_path / "p", noise=0.1, progress=False, workers=2)
    assert st.kept == {"strawberry->table": 2, "butter->bowl": 2}
    for a, b in zip(read_episodes(tmp_path / "s"), read_episodes(tmp_path / "p")):
        assert a.episode_id == b.episode_id
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.action, b.action)


def test_a_file_appears_under_its_name_only_when_complete(tmp_path):
    """The writer works under NAME.partial and renames on close: an interrupted writer leaves
    no cut-off file that ``read_episodes`` of the folder would trip on; a re-run replaces it."""
    write_episodes(tmp_path / "a.mcap", [_ep(10, 1)])
    with pytest.raises(KeyboardInterrupt):
        with EpisodeWriter(tmp_path / "b.mcap") as w:
            w.write(_ep(10, 2))
            assert not (tmp_path / "b.mcap").exists()  # nothing under the final name while writing
            raise KeyboardInterrupt
    assert not (tmp_path / "b.mcap").exists() and not (tmp_path / "b.mcap.partial").exists()
    assert [e.episode_id for e in read_episodes(tmp_path)] == ["ep1"]
    write_episodes(tmp_path / "b.mcap", [_ep(10, 2), _ep(10, 3)])  # the re-run
    assert [e.episode_id for e in read_episodes(tmp_path)] == ["ep1", "ep2", "ep3"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "b.mcap"]
