"""Resuming a collection (issue 18): a rerun keeps the tasks a run of the same request finished,
refuses a file of another request by name, and an interrupted ``collect --workers 2`` (Ctrl-C
to its group, or SIGTERM to it alone) leaves no ``.partial`` file.  Real pybullet DIRECT, 2 tasks
x 2 episodes; the signals go to a real ``skillmemo-sim`` process.  No timing bounds."""

from __future__ import annotations

import json
import signal

import pytest

pytest.importorskip("pybullet")

from running import Running, script  # noqa: E402

from skillmemo.protocol.episodes import read_episodes, read_metadata, write_episodes  # noqa: E402
from skillmemo.sim_bridge.cli import main  # noqa: E402
from skillmemo.sim_bridge.collect import COLLECT_RECORD, collect_demos  # noqa: E402

TASKS = ["strawberry->bowl", "lemon->plate"]
FILES = ["lemon-plate.mcap", "strawberry-bowl.mcap"]


def test_a_rerun_keeps_finished_tasks_and_refuses_another_request(tmp_path):
    out = tmp_path / "demos"
    first = collect_demos(TASKS, 2, out, noise=0.05, progress=False)
    assert first.reused == [] and sorted(f.name for f in out.glob("*.mcap")) == FILES
    rec = read_metadata(out / "lemon-plate.mcap")[COLLECT_RECORD]
    req = json.loads(rec["request"])
    assert (req["task"], req["episodes"], req["seed_offset"], req["noise"]) == ("lemon->plate", 2, 0, 0.05)
    assert int(rec["kept"]) == first.kept["lemon->plate"] == 2
    before = {f: (out / f).read_bytes() for f in FILES}

    # the same request: both tasks are finished, nothing is recorded again
    again = collect_demos(TASKS, 2, out, noise=0.05, progress=False)
    assert sorted(again.reused) == sorted(TASKS)
    assert (again.kept, again.attempts, again.steps) == (first.kept, first.attempts, first.steps)
    assert {f: (out / f).read_bytes() for f in FILES} == before
    assert json.loads((out / "collect.json").read_text())["reused"] == again.reused

    # another request into the same folder: refused by name before anything is collected
    for kwargs, says in (({"episodes_per_task": 3}, "episodes 2 (asked 3)"), ({"noise": 0.1}, "noise 0.05 (asked 0.1)"),
                         ({"seed_offset": 5}, "seed_offset 0 (asked 5)")):
        args = {"episodes_per_task": 2, "noise": 0.05, **kwargs}
        with pytest.raises(ValueError, match="holds another collection") as e:
            collect_demos(TASKS, args.pop("episodes_per_task"), out, progress=False, **args)
        assert says in str(e.value) and "--overwrite" in str(e.value)
    assert {f: (out / f).read_bytes() for f in FILES} == before

    # a file no collect recorded is not taken for a finished task either
    write_episodes(out / "lemon-plate.mcap", read_episodes(out / "strawberry-bowl.mcap"))
    with pytest.raises(ValueError, match="was not recorded by this collect"):
        collect_demos(TASKS, 2, out, noise=0.05, progress=False)
    (out / "lemon-plate.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(64))  # nor a damaged one
    with pytest.raises(ValueError, match="not a readable MCAP episode file.*--overwrite"):
        collect_demos(TASKS, 2, out, noise=0.05, progress=False)

    # only the missing task is recorded; a .partial left by a killed run is removed
    (out / "lemon-plate.mcap").unlink()
    (out / "lemon-plate.mcap.partial").write_bytes(b"cut off")
    third = collect_demos(TASKS, 2, out, noise=0.05, progress=False)
    assert third.reused == ["strawberry->bowl"] and third.kept == first.kept
    assert (out / "strawberry-bowl.mcap").read_bytes() == before["strawberry-bowl.mcap"]
    assert not list(out.glob("*.partial")) and len(read_episodes(out)) == 4

    # overwrite records anew, whatever the folder holds
    fresh = collect_demos(TASKS[:1], 1, out, noise=0.05, progress=False, overwrite=True)
    assert fresh.reused == [] and len(read_episodes(out / "strawberry-bowl.mcap")) == 1


def _partials(out):
    return sorted(p.name for p in out.glob("*.partial")) if out.is_dir() else []


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, True), (signal.SIGTERM, False)], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_parallel_collect_leaves_no_partial_file_and_resumes(tmp_path, sig, group):
    """Stopped while its two workers record (their ``.partial`` files exist): the workers are
    stopped, their files removed, one line with 130 / 143; the same command again finishes."""
    out = tmp_path / "demos"
    cmd = [script("skillmemo-sim"), "collect", "--tasks", ",".join(TASKS), "--episodes", "2", "--workers", "2",
           "--out", out, "--quiet"]
    run = Running(cmd)
    try:
        run.wait_until(lambda: _partials(out), "a worker's .partial file")
        rc, err = run.stop(sig, group=group)
        gone = run.group_gone()
    finally:
        run.kill()
    assert rc == 128 + sig, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    what = "terminated" if sig == signal.SIGTERM else "interrupted"
    assert f"skillmemo-sim collect: {what}; {out} holds the tasks finished so far" in err, err[-3000:]
    assert gone, "a collect worker outlived the command"
    assert _partials(out) == []
    kept = sorted(f.name for f in out.glob("*.mcap"))
    for f in kept:  # a file under its final name is whole
        assert len(read_episodes(out / f)) == 2
    assert main([str(c) for c in cmd[1:]]) == 0
    assert _partials(out) == [] and sorted(f.name for f in out.glob("*.mcap")) == FILES
    assert len(read_episodes(out)) == 4
    stats = json.loads((out / "collect.json").read_text())
    assert sorted(stats["reused"]) == sorted(t for t, f in zip(TASKS, ["strawberry-bowl.mcap", "lemon-plate.mcap"]) if f in kept)


def test_dart_demos_record_the_clean_action_from_the_states_noisy_execution_visits(tmp_path):
    """DART: the env executes the expert's action plus noise on dx, dy, dz; the label is the expert's
    own action.  Replaying the recorded observations through a fresh expert gives the recorded labels
    exactly, and the visited states differ from the noise-free demo of the same seed."""
    import numpy as np

    from skillmemo.protocol.episodes import read_episodes
    from skillmemo.sim_bridge.expert import ScriptedExpert

    clean = collect_demos(["lemon->bowl"], 1, tmp_path / "clean", progress=False)
    dart = collect_demos(["lemon->bowl"], 1, tmp_path / "dart", progress=False, dart=0.2)
    assert clean.kept == dart.kept == {"lemon->bowl": 1}
    (c,), (d,) = read_episodes(tmp_path / "clean"), read_episodes(tmp_path / "dart")
    assert d.meta["dart"] == {"std": 0.2, "dims": [0, 1, 2]} and "dart" not in c.meta
    expert = ScriptedExpert()
    expert.reset(d.task, d.task_tokens)
    replay = np.stack([expert.act(o) for o in d.obs])  # (T, 5) the clean labels
    np.testing.assert_array_equal(replay, d.action)
    n = min(len(c.obs), len(d.obs))
    assert np.abs(c.obs[:n, :3] - d.obs[:n, :3]).max() > 0.01  # the noise moved the arm elsewhere (m)
    with pytest.raises(ValueError, match="holds another collection: dart None"):  # a file of the noise-free request is not reused for DART
        collect_demos(["lemon->bowl"], 1, tmp_path / "clean", progress=False, dart=0.2)


def test_detour_demos_leave_the_expert_path_then_recover_and_record_the_expert_labels(tmp_path):
    """A recovery detour: for a few early steps the env executes a dive or a drift instead of the
    expert's action, then the expert takes over and still succeeds.  The span is in the episode's
    meta, the labels are the expert's own actions (a fresh expert replays them exactly), the arm
    visits states the plain demo of the same seed does not, and the request records the fraction."""
    import numpy as np

    from skillmemo.sim_bridge.collect import DETOUR_LEN, DETOUR_START
    from skillmemo.sim_bridge.expert import ScriptedExpert

    clean = collect_demos(["strawberry->bowl"], 2, tmp_path / "clean", progress=False)
    det = collect_demos(["strawberry->bowl"], 2, tmp_path / "detour", progress=False, detour=1.0)
    assert clean.kept == det.kept == {"strawberry->bowl": 2}
    for c, d in zip(read_episodes(tmp_path / "clean"), read_episodes(tmp_path / "detour")):
        assert d.success and "detour" not in c.meta
        start, end = d.meta["detour"]
        assert DETOUR_START[0] <= start <= DETOUR_START[1] and DETOUR_LEN[0] <= end - start <= DETOUR_LEN[1]
        expert = ScriptedExpert()
        expert.reset(d.task, d.task_tokens)
        np.testing.assert_array_equal(np.stack([expert.act(o) for o in d.obs]), d.action)  # (T, 5) clean labels
        assert np.abs(c.obs[end, :3] - d.obs[end, :3]).max() > 0.01  # the detour moved the arm elsewhere (m)
    req = json.loads(read_metadata(tmp_path / "detour" / "strawberry-bowl.mcap")[COLLECT_RECORD]["request"])
    assert req["detour"] == 1.0 and "detour" not in json.loads(
        read_metadata(tmp_path / "clean" / "strawberry-bowl.mcap")[COLLECT_RECORD]["request"])
    with pytest.raises(ValueError, match="detour=1.5 must be a fraction"):
        collect_demos(["strawberry->bowl"], 1, tmp_path / "bad", progress=False, detour=1.5)
