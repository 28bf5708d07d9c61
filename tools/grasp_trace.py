"""Where a checkpoint's grasps go wrong: every gripper close of every episode, against the expert.

    python tools/grasp_trace.py CKPT --task "strawberry->bowl" --episodes 40 [--seeds val] [--action-steps 4] [--out F.json]

Runs the policy on the first ``--episodes`` seeds of the range (validation by default) and, on the
same observations, the scripted expert (which only watches). For each close of the gripper
(command going from open to closed) it records the step, the TCP's xy distance to the task
object and its height above the grasp height (cm), and the expert's phase there (0 approach,
1 descend, 2 close). The summary counts the episodes won on the first close, won after a
missed one (a recovery), and lost; a policy that never saw a miss in its demos has no recoveries.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def closes(steps: list[dict]) -> list[dict]:
    """The gripper closes of one episode: the steps whose command is closed (> 0) after an open one
    (or at the first step), with the TCP's xy distance and height there in cm and the expert's phase."""
    return [{"step": i, "dxy_cm": round(100 * s["dxy"], 2), "dz_cm": round(100 * s["dz"], 2), "expert_phase": s["phase"]}
            for i, s in enumerate(steps) if s["grip"] > 0 and (i == 0 or steps[i - 1]["grip"] <= 0)]


def trace(ckpt: str, task: str, episodes: int, seeds: str, action_steps: int | None) -> dict:
    import torch

    from skillmemo.policy_client.runtime import load_policy
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.sim_bridge import env as E
    from skillmemo.sim_bridge.env import TabletopEnv
    from skillmemo.sim_bridge.expert import ScriptedExpert, grasp_height
    from skillmemo.sim_bridge.tasks import SEED_RANGES, parse_task

    torch.set_num_threads(1)
    t = parse_task(task)
    env = TabletopEnv(task=t.short)
    pol = load_policy(ckpt, **({"action_steps": action_steps} if action_steps else {}))
    expert = ScriptedExpert(max_dpos=env.config.max_dpos, max_dyaw=env.config.max_dyaw)
    so, gz = E.obj_slot(t.obj).start, grasp_height(t.obj)
    reset = pol.reset

    def both_reset(name, tokens):  # the expert starts each episode with the policy
        expert.reset(name, tokens)
        reset(name, tokens)

    pol.reset = both_reset
    rows = []
    try:
        for seed in SEED_RANGES[seeds][:episodes]:
            steps: list[dict] = []

            def on_step(k, obs, action, tel, res):
                expert.act(obs)
                ee, obj = obs[0:3], obs[so + 1: so + 4]
                steps.append({"grip": float(action[4]), "dxy": float(np.hypot(*(obj[:2] - ee[:2]))),
                              "dz": float(ee[2] - gz), "phase": int(expert.phase)})

            r = run_episode(env, pol, seed, on_step=on_step)
            rows.append({"seed": int(seed), "success": bool(r.success), "steps": r.steps, "closes": closes(steps)})
    finally:
        pol.reset = reset
        env.close()
    won = [r for r in rows if r["success"]]
    return {"ckpt": ckpt, "task": t.short, "seeds": seeds, "action_steps": action_steps, "episodes": len(rows),
            "won_first_close": sum(len(r["closes"]) == 1 for r in won),
            "won_after_a_miss": sum(len(r["closes"]) > 1 for r in won),
            "lost": len(rows) - len(won),
            "first_close_dxy_cm_median": float(np.median([r["closes"][0]["dxy_cm"] for r in rows if r["closes"]])) if rows else None,
            "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="grasp_trace", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt")
    ap.add_argument("--task", default="strawberry->bowl")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seeds", choices=("val", "test"), default="val")
    ap.add_argument("--action-steps", type=int, default=None, help="actions executed per chunk (default: the checkpoint's)")
    ap.add_argument("--out", default=None, help="write the whole trace as JSON here")
    a = ap.parse_args(argv)
    res = trace(a.ckpt, a.task, a.episodes, a.seeds, a.action_steps)
    if a.out:
        from skillmemo.study.common import write_json

        write_json(Path(a.out), res)
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
