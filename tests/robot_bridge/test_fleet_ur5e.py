"""skillmemo-robot --env-factory ur5e: a fleet robot drives the UR5e env (pybullet backend,
real time) with a real memd, the rest of its flags unchanged."""

import json

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")
torch = pytest.importorskip("torch")

from skillmemo.memory_server.process import free_port  # noqa: E402


@pytest.mark.timeout(600)
def test_fleet_robot_on_the_ur5e_env(memd, tmp_path):
    from test_policy_memd import MODEL, _episodes, _ready

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy
    from skillmemo.study.fleet import main

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    ckpt = tmp_path / "egts.pt"
    save_checkpoint(ckpt, pol)
    client = memd.client(timeout=2.0)
    _ready(client)
    build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    client.close()
    log = tmp_path / "ur5e.jsonl"
    env_args = ["arm_args={\"servo_hz\": 120.0}", "sim_perception=true", f"listen=[\"tcp/127.0.0.1:{free_port()}\"]",
                "max_steps=12", "hold_after_s=2.0", "stop_after_s=20.0", "staleness_s=10.0", "perception_wait_s=30.0"]
    argv = ["--ckpt", str(ckpt), "--bank", "fleet", "--robot-id", "ur5e-1", "--tasks", "strawberry->bowl,lemon->plate",
            "--episodes", "2", "--log", str(log), "--delta", "-1.0", "--deadline-s", "1.0", "--connect", memd.endpoint,
            "--env-factory", "ur5e"] + [x for a in env_args for x in ("--env-arg", a)]
    assert main(argv) == 0
    recs = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert [r["task"] for r in recs] == ["strawberry->bowl", "lemon->plate"]
    assert all(1 <= r["steps"] <= 12 for r in recs)
    assert sum(r["status"].get("ok", 0) for r in recs) >= 1  # the memory answered


@pytest.mark.timeout(600)
def test_fleet_robot_with_async_planning_completes_an_episode(memd, tmp_path):
    """--async-planning: the robot plans through AsyncPlanner (its log line counts late steps)
    and still grows the bank: its observations reach the lifelong insert."""
    from test_policy_memd import MODEL, _episodes, _ready

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy
    from skillmemo.study.fleet import main

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    ckpt = tmp_path / "egts.pt"
    save_checkpoint(ckpt, pol)
    client = memd.client(timeout=5.0)
    _ready(client)
    build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    log = tmp_path / "async.jsonl"
    env_args = ["arm_args={\"servo_hz\": 120.0}", "sim_perception=true", f"listen=[\"tcp/127.0.0.1:{free_port()}\"]",
                "max_steps=16", "hold_after_s=2.0", "stop_after_s=20.0", "staleness_s=10.0", "perception_wait_s=30.0"]
    argv = ["--ckpt", str(ckpt), "--bank", "fleet", "--robot-id", "ur5e-a", "--tasks", "strawberry->bowl",
            "--episodes", "1", "--log", str(log), "--delta", "-1.0", "--deadline-s", "1.0", "--connect", memd.endpoint,
            "--env-factory", "ur5e", "--async-planning"] + [x for a in env_args for x in ("--env-arg", a)]
    assert main(argv) == 0
    (rec,) = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert rec["planning"] == "async" and rec["late_steps"] >= 0 and 1 <= rec["steps"] <= 16
    assert sum(rec["status"].values()) >= 1  # chunks were planned and counted
    client.close()
