"""Robot loop benchmark: the pybullet UR5e through the robot stack (safety layer, 120 Hz servo loop,
perception over Zenoh, 10 Hz env), in real time on this machine.

Run:  python bench/bench_robot.py [--episodes 3] [--quick]
Writes bench/results/robot.json.  Reports, per run: servo loop rate achieved against nominal,
period jitter p50/p99 (|period - 1/rate|), servo overruns (wake-ups a full period late), env
step overruns (act + step longer than the 100 ms period), commands outside the limits (goal 0),
late chunks and the chunk age when its first action is applied (planner runs).

Runs, in one process, same machine, same load (``uptime`` recorded next to each):
* ``idle``: the servo loop holding still, no policy (the baseline: what the loop costs alone);
* ``expert``: the scripted expert (act() in microseconds) for --episodes episodes;
(the runs below keep the servo thread at SCHED_FIFO 50, the setting a robot PC should use)
* ``egts_sync``: an untrained EGTS policy of the default size with a real memd, planning each
  chunk inside act() (today's runtime);
* ``expert_rt``: the same with the servo thread at SCHED_FIFO priority 50 (``rt_priority``);
* ``egts_async``: the same policy and memd through AsyncPlanner (planning the next chunk while
  the current one runs), look-ahead "auto" (from the measured planning time);
* ``egts_async_half``: the same with the look-ahead fixed at Ta // 2.

Goal (issue 21): rate within 2% of nominal, 0 commands outside the limits.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import save  # noqa: E402


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def rig():
    from skillmemo.memory_server.process import free_port
    from skillmemo.client.session import ZenohArgs
    from skillmemo.robot_bridge.env import UR5eEnv
    from skillmemo.sim_bridge.arm import PybulletArm

    ep = f"tcp/127.0.0.1:{free_port()}"
    sess = ZenohArgs(mode="peer", listen=[ep]).open()
    arm = PybulletArm(servo_hz=120.0)
    pub = arm.publish_perception(sess, "tabletop", 30.0)
    env = UR5eEnv(backend=arm, connect=(ep,), task="strawberry->bowl", max_steps=150, perception_wait_s=30.0)

    def close():
        pub.close()
        env.close()
        sess.close()

    return env, close


def run_episodes(env, policy, seeds, name: str) -> dict:
    from skillmemo.protocol.rollout import run_episode

    reps, succ, steps = [], 0, 0
    l0 = load()
    for s in seeds:
        r = run_episode(env, policy, s)
        reps.append(env.last_info["servo"])
        succ += int(r.success)
        steps += r.steps
        print(f"  {name} seed {s}: success={r.success} steps={r.steps} servo={ {k: (round(v, 2) if isinstance(v, float) else v) for k, v in reps[-1].items()} }",
              flush=True)
    cyc = sum(r["cycles"] for r in reps)
    out = {
        "episodes": len(seeds), "successes": succ, "env_steps": steps, "servo_cycles": cyc,
        "nominal_hz": reps[0]["nominal_hz"],
        "rate_hz": float(np.average([r["rate_hz"] for r in reps], weights=[r["cycles"] for r in reps])),
        "jitter_ms_p50": float(np.median([r["jitter_ms_p50"] for r in reps])),
        "jitter_ms_p99": float(np.max([r["jitter_ms_p99"] for r in reps])),
        "servo_overruns": sum(r["overruns"] for r in reps),
        "outside_limits": sum(r["outside_limits"] for r in reps),
        "faults": [r["fault"] for r in reps if r["fault"]],
        "env_step_overruns": reps[-1]["step_overruns"],
        "load_before": l0, "load_after": load(),
    }
    out["rate_vs_nominal"] = out["rate_hz"] / out["nominal_hz"]
    return out


def idle(env, seconds: float) -> dict:
    env.reset(0)
    l0 = load()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        env.servo.set_target(env.servo.latest_state().tcp_pose)  # keep the command watchdog fed
        time.sleep(0.05)
    env.servo.close()
    rep = env.servo_report()
    return {"seconds": seconds, "nominal_hz": rep["nominal_hz"], "rate_hz": rep["rate_hz"],
            "rate_vs_nominal": rep["rate_hz"] / rep["nominal_hz"], "jitter_ms_p50": rep["jitter_ms_p50"],
            "jitter_ms_p99": rep["jitter_ms_p99"], "servo_overruns": rep["overruns"], "outside_limits": rep["outside_limits"],
            "load_before": l0, "load_after": load()}


def egts(memd_dir: str):
    import torch

    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.protocol.episodes import Episode
    from skillmemo.protocol.errors import MemoryUnavailable

    torch.set_num_threads(1)
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(obs_dim=70, action_dim=5, task_vocab=(5, 4))).eval()  # default size, untrained
    memd = MemdProcess(memd_dir).start()
    client = memd.client(timeout=2.0)
    t_end = time.monotonic() + 30
    while True:
        try:
            client.list_banks()
            break
        except MemoryUnavailable:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)
    rng = np.random.default_rng(0)
    eps = [Episode(obs=rng.normal(size=(64, 70)).astype(np.float32), action=np.zeros((64, 5), np.float32),
                   task="put strawberry in bowl", task_tokens=np.array([0, 0]), success=True,
                   timestamps=np.arange(64) / 10.0, episode_id=f"d{i}") for i in range(8)]
    build_memory(pol, eps, client, MemoryBuildConfig(bank="bench", segment_len=16))
    fusion = FusionConfig(bank="bench", delta=-1.0, lam=0.5, top_n=4, deadline_s=0.05, insert_on_success=False,
                          report_feedback=False, log_every_s=60.0)
    return SkillMemoPolicy(pol, client, fusion, owns_memory=True), memd


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--idle-s", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true", help="1 episode per run, 5 s idle")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.idle_s = 1, 5.0
    from skillmemo.robot_bridge.planner import AsyncPlanner
    from skillmemo.sim_bridge.expert import ScriptedExpert

    seeds = list(range(2_000_000, 2_000_000 + args.episodes))
    env, close = rig()
    res: dict = {"command": "python bench/bench_robot.py" + (" --quick" if args.quick else f" --episodes {args.episodes}")}
    try:
        print(f"idle servo loop {args.idle_s:.0f} s ...", flush=True)
        res["idle"] = idle(env, args.idle_s)
        print(res["idle"], flush=True)
        print("expert ...", flush=True)
        res["expert"] = run_episodes(env, ScriptedExpert(), seeds, "expert")
        print("expert, servo thread SCHED_FIFO 50 ...", flush=True)
        env.servo.rt_priority = 50
        res["expert_rt"] = run_episodes(env, ScriptedExpert(), seeds, "expert_rt")
        res["expert_rt"]["realtime"] = env.servo.rt_active
        with tempfile.TemporaryDirectory() as d:
            policy, memd = egts(d)
            try:
                print("egts sync ...", flush=True)
                env.step_overruns = 0
                res["egts_sync"] = run_episodes(env, policy, seeds, "egts_sync")
                print("egts async ...", flush=True)
                env.step_overruns = 0
                for name, lead in (("egts_async", "auto"), ("egts_async_half", None)):
                    print(f"{name} ...", flush=True)
                    env.step_overruns = 0
                    planner = AsyncPlanner(policy, owns_policy=False, lead=lead)
                    res[name] = run_episodes(env, planner, seeds, name)
                    res[name]["planner"] = planner.report()
                    planner.close()
            finally:
                policy.close()
                memd.close()
    finally:
        close()
    for k in ("idle", "expert", "expert_rt", "egts_sync", "egts_async", "egts_async_half"):
        r = res[k]
        print(f"{k:10s} rate {r['rate_hz']:.2f}/{r['nominal_hz']:.0f} Hz ({100 * (r['rate_vs_nominal'] - 1):+.2f}%)  "
              f"jitter p50 {r['jitter_ms_p50']:.2f} ms p99 {r['jitter_ms_p99']:.2f} ms  overruns {r['servo_overruns']}  "
              f"outside limits {r['outside_limits']}  env step overruns {r.get('env_step_overruns', '-')}  load {r['load_before']}")
    for k in ("egts_async", "egts_async_half"):
        print(f"planner {k}:", res[k]["planner"])
    path = save("robot", res)
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
