"""UR5eEnv on the ur-rtde backend (its interfaces a test double), perception from a publisher on
a real Zenoh session: reset servos to start_pose through the safety layer, steps move the
commanded TCP, a protective stop read from the controller ends the episode with info["safety"],
and a TCP outside the workspace is refused at reset."""

import threading
import time

import numpy as np
import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.protocol.arm import BIT_PROTECTIVE_STOP, ObjectPose, PerceptionFrame, encode_frame, perception_key
from skillmemo.client.session import ZenohArgs
from skillmemo.robot_bridge.env import UR5eEnv
from skillmemo.robot_bridge.safety import violations
from skillmemo.robot_bridge.ur_rtde import URRtdeArm

from test_ur_rtde import FakeControl, FakeReceive

CALM = dict(hold_after_s=2.0, stop_after_s=20.0, staleness_s=10.0, perception_wait_s=30.0, start_timeout_s=120.0)


class Perception:
    """A lab's perception: publishes one strawberry and one bowl at 30 Hz."""

    def __init__(self):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = ZenohArgs(mode="peer", listen=[self.endpoint]).open()
        self.pub = self.session.declare_publisher(perception_key("tabletop"))
        self.stop = threading.Event()
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self):
        seq = 0
        while not self.stop.wait(1 / 30):
            f = PerceptionFrame(seq=seq, stamp=time.time(),
                                objects=[ObjectPose("strawberry", [0.5, 0.1, 0.021], [0.0, 0.0, 0.0, 1.0])],
                                receptacles=[ObjectPose("bowl", [0.6, -0.1, 0.0], [0.0, 0.0, 0.0, 1.0])])
            self.pub.put(encode_frame(f))
            seq += 1

    def close(self):
        self.stop.set()
        self.t.join(5)
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def perception():
    p = Perception()
    yield p
    p.close()


def _env(perception, start=None, **kw):
    r = FakeReceive()
    if start is not None:
        r.pose = list(start)
    c = FakeControl(r)
    arm = URRtdeArm(host="double", gripper=False, interfaces=(c, r))
    env = UR5eEnv(backend=arm, connect=(perception.endpoint,), start_pose=(0.42, 0.05, 0.22, 0.1), **{**CALM, **kw})
    return env, c, r


@pytest.mark.timeout(300)
def test_reset_steps_and_protective_stop(perception):
    env, c, r = _env(perception, max_steps=200)
    try:
        obs = env.reset()
        assert np.allclose(obs[:3], [0.42, 0.05, 0.22], atol=0.005)  # servoed to start_pose
        assert obs[6] == 1.0 and np.allclose(obs[7:10], [0.5, 0.1, 0.021], atol=1e-6)  # the strawberry slot
        assert np.allclose(obs[62:65], np.array([0.5, 0.1, 0.021]) - obs[:3], atol=1e-5)  # goal features
        z0 = obs[2]
        for _ in range(50):  # up: the commanded TCP rises (however slowly the loop runs at this load)
            res = env.step(np.array([0, 0, 1.0, 0, 0], np.float32))
            if res.obs[2] > z0 + 0.01:
                break
        assert res.obs[2] > z0 + 0.01 and not res.done
        r.bits = 1 << BIT_PROTECTIVE_STOP
        for _ in range(100):
            res = env.step(np.zeros(5, np.float32))
            if res.done:
                break
        assert res.done and res.info["safety"] == "protective_stop"
    finally:
        env.close()
    lim = env.limits
    prev = None
    for pose, *_ in c.servo_args:
        if prev is not None:
            assert violations(prev, np.asarray(pose), lim, 1 / 125.0) == []
        prev = np.asarray(pose)
    assert [x for x in c.calls if x != "kickWatchdog"][-3:] == ["servoStop", "stopScript", "disconnect"]


def test_tcp_outside_the_workspace_is_refused_at_reset(perception):
    env, c, r = _env(perception, start=[0.9, 0.0, 0.25, 3.14159, 0.0, 0.0])
    try:
        with pytest.raises(RuntimeError, match="outside the safety limits"):
            env.reset()
        assert c.servo_args == []  # nothing was sent
    finally:
        env.close()
