"""LeRobotDataset v3.0 in and out, checked against a dataset lerobot 0.6.1 wrote itself.

``fixtures/lerobot061_ur5e_pick`` was written by ``fixtures/make_lerobot_fixture.py`` in a
scratch venv with lerobot 0.6.1 (Python 3.12, torch 2.11); an export of ours was loaded there with
``fixtures/load_in_lerobot.py`` (``LeRobotDataset(repo_id, root=...)``, every frame compared).
CI has no lerobot, so these tests hold our files to the fixture's layout, schemas and metadata.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402

from skillmemo.protocol.episodes import Episode, read_episodes  # noqa: E402
from skillmemo.robot_bridge.lerobot_dataset import LeRobotFormatError, export_lerobot, import_lerobot  # noqa: E402

FIX = Path(__file__).parent / "fixtures" / "lerobot061_ur5e_pick"
TOKENS = {"pick the cube": [0], "place the cube": [1]}


def fixture_frames():
    """The frames make_lerobot_fixture.py drew: the same generator, the same order of draws."""
    rng = np.random.default_rng(0)
    out = []
    for e in range(3):
        st, ac = [], []
        for _ in range(12 + 3 * e):
            st.append(rng.standard_normal(6).astype(np.float32))
            ac.append(rng.standard_normal(3).astype(np.float32))
        out.append((np.stack(st), np.stack(ac)))
    return out


def demo_episodes(n=3):
    rng = np.random.default_rng(1)
    # the fixture's sizes (6, 3), so the schemas compare column for column
    return [Episode(rng.standard_normal((5 + i, 6)), rng.standard_normal((5 + i, 3)), ["reach", "push"][i % 2], [i % 2, 1],
                    i != 1, np.arange(5 + i) / 10.0, f"ep{i}", {"control_hz": 10.0, "seed": 100 + i,
                                                               "obs_names": list("abcdef"), "action_names": ["u", "v", "w"]})
            for i in range(n)]


def test_a_dataset_written_by_lerobot_imports_frame_for_frame():
    eps = import_lerobot(FIX, TOKENS)
    assert [(e.task, len(e)) for e in eps] == [("pick the cube", 12), ("place the cube", 15), ("pick the cube", 18)]
    for e, (st, ac) in zip(eps, fixture_frames()):
        np.testing.assert_array_equal(e.obs, st)  # float32 stored and read back: exact
        np.testing.assert_array_equal(e.action, ac)
        np.testing.assert_allclose(e.timestamps, np.arange(len(e)) / 10.0, atol=1e-6)  # float32 timestamps
        assert e.success and e.meta["success_source"] == "assumed" and e.meta["control_hz"] == 10.0
        assert e.meta["obs_names"] == ["x", "y", "z", "qx", "grip", "obj"] and e.meta["robot_type"] == "ur5e"
    assert [e.task_tokens.tolist() for e in eps] == [[0], [1], [0]]
    assert not any(e.success for e in import_lerobot(FIX, TOKENS, assume_success=False))


def test_a_lerobot_dataset_trains_a_skillmemo_policy():
    torch = pytest.importorskip("torch")
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    torch.set_num_threads(1)
    tiny = dict(latent_dim=16, encoder_hidden=32, channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4,
                diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4, n_experts=3)
    res, ds = train_policy(import_lerobot(FIX, TOKENS), tiny, TrainConfig(steps=20, batch_size=16, log_every=1, progress=False))
    assert (res.policy.cfg.obs_dim, res.policy.cfg.action_dim, res.policy.cfg.task_vocab) == (6, 3, (2,))
    assert res.policy.trained_tasks == {"pick the cube": (0,), "place the cube": (1,)}
    assert all(np.isfinite(r["mse"]) for r in res.history)


def test_an_export_has_the_layout_schemas_and_metadata_lerobot_writes(tmp_path):
    info = export_lerobot(demo_episodes(), tmp_path / "ds")
    ours, theirs = tmp_path / "ds", FIX
    assert sorted(p.relative_to(ours).as_posix() for p in ours.rglob("*") if p.is_file()) == \
        sorted(p.relative_to(theirs).as_posix() for p in theirs.rglob("*") if p.is_file())
    ti, oi = json.loads((theirs / "meta/info.json").read_text()), json.loads((ours / "meta/info.json").read_text())
    assert set(oi) == set(ti) and oi["codebase_version"] == "v3.0" and oi["data_path"] == ti["data_path"]
    assert list(oi["features"]) == list(ti["features"])  # the same features, in the same order
    assert {k: v["dtype"] for k, v in oi["features"].items()} == {k: v["dtype"] for k, v in ti["features"].items()}
    assert (info["fps"], info["total_episodes"], info["total_frames"], info["total_tasks"]) == (10, 3, 18, 2)

    for rel in ("data/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        so, st = pq.read_schema(ours / rel), pq.read_schema(theirs / rel)
        assert [(f.name, str(f.type)) for f in so] == [(f.name, str(f.type)) for f in st], rel
    so, st = pq.read_schema(ours / "data/chunk-000/file-000.parquet"), pq.read_schema(theirs / "data/chunk-000/file-000.parquet")
    hf = lambda s: {k: {kk: vv for kk, vv in v.items()} for k, v in json.loads(s.metadata[b"huggingface"])["info"]["features"].items()}  # noqa: E731
    assert list(hf(so)) == list(hf(st)) and hf(so)["timestamp"] == hf(st)["timestamp"]
    assert hf(so)["observation.state"]["_type"] == hf(st)["observation.state"]["_type"] == "List"
    assert json.loads(pq.read_schema(ours / "meta/tasks.parquet").metadata[b"pandas"])["index_columns"] == ["task"]

    eo = pq.read_schema(ours / "meta/episodes/chunk-000/file-000.parquet")
    et = pq.read_schema(theirs / "meta/episodes/chunk-000/file-000.parquet")
    theirs_cols = {f.name: str(f.type) for f in et}
    ours_cols = {f.name: str(f.type) for f in eo}
    assert {k: ours_cols.get(k) for k in theirs_cols} == theirs_cols  # every lerobot column, with its type
    assert sorted(set(ours_cols) - set(theirs_cols)) == ["skillmemo/episode_id", "skillmemo/seed", "skillmemo/success",
                                                          "skillmemo/task_tokens"]
    stats_o, stats_t = json.loads((ours / "meta/stats.json").read_text()), json.loads((theirs / "meta/stats.json").read_text())
    assert {k: sorted(v) for k, v in stats_o.items()} == {k: sorted(v) for k, v in stats_t.items()}


def test_export_then_import_gives_the_episodes_back(tmp_path):
    eps = demo_episodes()
    export_lerobot(eps, tmp_path / "ds")
    back = import_lerobot(tmp_path / "ds", {"reach": [0, 1], "push": [1, 1]})
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.action, b.action)
        assert (a.task, a.task_tokens.tolist(), a.success, a.episode_id) == (b.task, b.task_tokens.tolist(), b.success, b.episode_id)
        assert b.meta["seed"] == a.meta["seed"] and b.meta["success_source"] == "skillmemo/success"
    with pytest.raises(ValueError, match=r"task 'push' was recorded with tokens \[1, 1\], the map gives \[0, 0\]"):
        import_lerobot(tmp_path / "ds", {"reach": [0, 1], "push": [0, 0]})


def test_bad_inputs_are_refused_by_name_and_leave_nothing(tmp_path):
    with pytest.raises(ValueError, match=r"tasks \['place the cube'\] have no tokens"):
        import_lerobot(FIX, {"pick the cube": [0]})
    with pytest.raises(LeRobotFormatError, match="no meta/info.json"):
        import_lerobot(tmp_path, TOKENS)
    bad = tmp_path / "bad"
    (bad / "meta").mkdir(parents=True)
    (bad / "meta/info.json").write_text("{not json")
    with pytest.raises(LeRobotFormatError, match="not valid JSON"):
        import_lerobot(bad, TOKENS)
    (bad / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(LeRobotFormatError, match="codebase_version 'v2.1'"):
        import_lerobot(bad, TOKENS)
    with pytest.raises(LeRobotFormatError, match="no feature 'observation.images.top'"):
        import_lerobot(FIX, TOKENS, state_key="observation.images.top")
    with pytest.raises(FileExistsError):
        export_lerobot(demo_episodes(), bad)
    eps = demo_episodes()
    eps[1].meta["control_hz"] = 20.0
    with pytest.raises(ValueError, match="give fps= explicitly"):
        export_lerobot(eps, tmp_path / "mixed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]  # no partial folder left


def test_cli_export_and_import(tmp_path):
    from skillmemo.protocol.episodes import write_episodes

    write_episodes(tmp_path / "d.mcap", demo_episodes())
    run = lambda *a: subprocess.run([sys.executable, "-m", "skillmemo.robot_bridge.lerobot_cli", *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=120)
    p = run("export", str(tmp_path / "d.mcap"), str(tmp_path / "ds"))
    assert p.returncode == 0 and "3 episodes, 18 frames at 10 fps" in p.stdout, p.stderr
    p = run("import", str(FIX), str(tmp_path / "in"), "--task-tokens", json.dumps(TOKENS))
    assert p.returncode == 0 and "read 3 episodes (45 frames)" in p.stdout, p.stderr
    assert len(read_episodes(tmp_path / "in" / "demos.mcap")) == 3
    p = run("import", str(FIX), str(tmp_path / "in2"), "--task-tokens", '{"pick the cube": [0]}')
    assert p.returncode == 2 and "have no tokens" in p.stderr and "Traceback" not in p.stderr
