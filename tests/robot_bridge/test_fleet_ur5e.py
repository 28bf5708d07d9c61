"""skillmemo-robot --env-factory ur5e: a fleet robot drives the UR5e env (pybullet backend,
real time) with a real memd, the rest of its flags unchanged."""

import json

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")
torch = pytest.importorskip("torch")

from skillmemo.memory_server.process import free_port  # noqa: E402


def _robot_argv(memd, tmp_path, log, robot_id, max_steps):
    """An untrained checkpoint, a bank "fleet" built from it in ``memd``, and skillmemo-robot's
    flags for the UR5e env (pybullet backend, perception on Zenoh, generous limits)."""
    from test_policy_memd import MODEL, _episodes, _ready

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    ckpt = tmp_path / "egts.pt"
    save_checkpoint(ckpt, pol)
    client = memd.client(timeout=5.0)
    try:
        _ready(client)
        build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    finally:
        client.close()
    env_args = ["arm_args={\"servo_hz\": 120.0}", "sim_perception=true", f"listen=[\"tcp/127.0.0.1:{free_port()}\"]",
                f"max_steps={max_steps}", "hold_after_s=2.0", "stop_after_s=20.0", "staleness_s=10.0", "perception_wait_s=30.0"]
    return (["--ckpt", str(ckpt), "--bank", "fleet", "--robot-id", robot_id, "--log", str(log), "--delta", "-1.0",
             "--deadline-s", "1.0", "--connect", memd.endpoint, "--env-factory", "ur5e"]
            + [x for a in env_args for x in ("--env-arg", a)])


@pytest.mark.timeout(600)
def test_fleet_robot_on_the_ur5e_env(memd, tmp_path):
    from skillmemo.study.fleet import main

    log = tmp_path / "ur5e.jsonl"
    argv = _robot_argv(memd, tmp_path, log, "ur5e-1", 12) + ["--tasks", "strawberry->bowl,lemon->plate", "--episodes", "2"]
    assert main(argv) == 0
    recs = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert [r["task"] for r in recs] == ["strawberry->bowl", "lemon->plate"]
    assert all(1 <= r["steps"] <= 12 for r in recs)
    assert sum(r["status"].get("ok", 0) for r in recs) >= 1  # the memory answered
    assert all(r["planning"] == "sync" and r["late_steps"] is None for r in recs)  # the default


@pytest.mark.timeout(600)
def test_fleet_robot_with_async_planning_completes_an_episode(memd, tmp_path):
    """--async-planning: the robot plans through AsyncPlanner (its log line counts late steps)."""
    from skillmemo.study.fleet import main

    log = tmp_path / "async.jsonl"
    argv = _robot_argv(memd, tmp_path, log, "ur5e-a", 16) + ["--tasks", "strawberry->bowl", "--episodes", "1", "--async-planning"]
    assert main(argv) == 0
    (rec,) = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert rec["planning"] == "async" and rec["late_steps"] >= 0 and 1 <= rec["steps"] <= 16
    assert sum(rec["status"].values()) >= 1  # chunks were planned and counted
