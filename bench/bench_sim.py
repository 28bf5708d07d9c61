"""sim_bridge benchmark: control steps/s (state-only and with the camera), expert episode wall time,
expert success on every object-receptacle pair, reset and render costs.

Run:  python bench/bench_sim.py [--episodes-per-pair 10] [--quick]
Writes bench/results/sim.json.  Single process, single thread (BLAS pinned to 1 thread;
pybullet itself is single-threaded), so "per second" figures are per core.  Both wall-clock and
process CPU time are reported: on a shared machine the CPU-time figure is the per-core cost.

Baselines measured in the same run:
* raw physics: the same number of ``stepSimulation`` calls per control step on the same scene,
  with no IK, motors or observation; the ratio shows the control layer's overhead;
* rendering with the original UR visual meshes against the low-poly visuals the env uses.

Targets (issue 4, 2-core machine): >= 300 state-only control steps/s per core; an expert
episode in <= 1 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def _timed(fn, n):
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n


def bench_steps(camera: bool, n_steps: int, seed: int = 0) -> dict:
    from skillmemo.sim_bridge.env import TabletopEnv

    env = TabletopEnv(task="corn->pot", camera=camera, max_steps=10**6)
    rng = np.random.default_rng(seed)
    env.reset(seed)
    actions = rng.uniform(-0.6, 0.6, (n_steps, 5)).astype(np.float32)
    it = iter(actions)
    for _ in range(10):
        env.step(next(iter(actions)))
    wall, cpu = _timed(lambda: env.step(next(it)), n_steps - 10)
    # raw physics baseline on the same scene: the same number of stepSimulation calls
    p, c, sub = env._pb, env.client, env.config.substeps

    def raw():
        for _ in range(sub):
            p.stepSimulation(physicsClientId=c)

    raw_wall, raw_cpu = _timed(raw, max(50, n_steps // 4))
    rw, rc = _timed(lambda: env.reset(int(rng.integers(0, 10**6))), 30)
    env.close()
    return {
        "camera": camera,
        "steps": n_steps,
        "steps_per_s_wall": 1.0 / wall,
        "steps_per_s_cpu": 1.0 / cpu,
        "ms_per_step_wall": 1e3 * wall,
        "ms_per_step_cpu": 1e3 * cpu,
        "raw_physics_ms_per_step_cpu": 1e3 * raw_cpu,
        "overhead_ratio_vs_raw_physics": cpu / raw_cpu,
        "reset_ms_wall": 1e3 * rw,
        "reset_ms_cpu": 1e3 * rc,
    }


def bench_expert(episodes_per_pair: int) -> dict:
    from skillmemo.sim_bridge.env import TabletopEnv
    from skillmemo.sim_bridge.evaluate import wilson_interval
    from skillmemo.sim_bridge.expert import ScriptedExpert
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.sim_bridge.tasks import ALL_PAIRS, VAL_SEEDS

    env = TabletopEnv()
    ex = ScriptedExpert()
    walls, cpus, steps = [], [], []
    per_pair = {}
    for task in ALL_PAIRS:
        env.set_task(task)
        ok = 0
        for i in range(episodes_per_pair):
            c0 = time.process_time()
            r = run_episode(env, ex, VAL_SEEDS.start + i)
            cpus.append(time.process_time() - c0)
            walls.append(r.wall_time)
            steps.append(r.steps)
            ok += int(r.success)
        lo, hi = wilson_interval(ok, episodes_per_pair)
        per_pair[task.short] = {"successes": ok, "episodes": episodes_per_pair, "rate": ok / episodes_per_pair, "ci95": [lo, hi]}
    env.close()
    total = sum(v["successes"] for v in per_pair.values())
    n = len(ALL_PAIRS) * episodes_per_pair
    return {
        "episodes": n,
        "success_rate": total / n,
        "success_ci95": list(wilson_interval(total, n)),
        "min_pair_rate": min(v["rate"] for v in per_pair.values()),
        "per_pair": per_pair,
        "episode_wall_s_median": statistics.median(walls),
        "episode_wall_s_p90": float(np.percentile(walls, 90)),
        "episode_wall_s_max": max(walls),
        "episode_cpu_s_median": statistics.median(cpus),
        "episode_steps_median": statistics.median(steps),
        "episode_steps_max": max(steps),
        "expert_steps_per_s_wall": sum(steps) / sum(walls),
        "expert_steps_per_s_cpu": sum(steps) / sum(cpus),
        "seeds": f"VAL_SEEDS[0:{episodes_per_pair}]",
    }


def bench_render(n: int = 20) -> dict:
    from skillmemo.sim_bridge._pybullet import import_pybullet

    p = import_pybullet()

    from skillmemo.sim_bridge import robot as R
    from skillmemo.sim_bridge.env import CAMERA_EYE, CAMERA_TARGET

    out = {}
    for label, low in (("low_poly", True), ("original_meshes", False)):
        c = p.connect(p.DIRECT)
        rob = p.loadURDF(R.urdf_path(low_poly_visuals=low), useFixedBase=True, physicsClientId=c)
        for j, q in zip(range(1, 7), R.HOME_JOINTS):
            p.resetJointState(rob, j, q, physicsClientId=c)
        view = p.computeViewMatrix(CAMERA_EYE, CAMERA_TARGET, [0, 0, 1], physicsClientId=c)
        proj = p.computeProjectionMatrixFOV(55, 1.0, 0.05, 4.0, physicsClientId=c)
        for size in (96, 128):
            fn = lambda: p.getCameraImage(size, size, view, proj, renderer=p.ER_TINY_RENDERER,  # noqa: E731
                                          flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=c)
            fn()
            _, cpu = _timed(fn, n)
            out[f"{label}_{size}px_ms_cpu"] = 1e3 * cpu
        p.disconnect(c)
    out["original_over_low_poly_96px"] = out["original_meshes_96px_ms_cpu"] / out["low_poly_96px_ms_cpu"]
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes-per-pair", type=int, default=10, help="expert episodes per object-receptacle pair")
    ap.add_argument("--steps", type=int, default=1000, help="control steps for the steps/s figures")
    ap.add_argument("--quick", action="store_true", help="2 episodes per pair, 300 steps")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "sim.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes_per_pair, args.steps = 2, 300
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        state = bench_steps(False, args.steps)
        cam = bench_steps(True, max(100, args.steps // 4))
        render = bench_render()
        expert = bench_expert(args.episodes_per_pair)
        total = time.perf_counter() - t0
    res = {
        "benchmark": "sim",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "config": {"control_hz": 10, "physics_hz": 240, "camera_px": 96},
        "state_only": state,
        "camera": cam,
        "render": render,
        "expert": expert,
        "targets": {
            "state_steps_per_s_per_core>=300": state["steps_per_s_cpu"] >= 300,
            "expert_episode_wall_s<=1": expert["episode_wall_s_max"] <= 1.0,
            "expert_success_each_pair>=0.95": expert["min_pair_rate"] >= 0.95,
        },
        "bench_wall_s": total,
    }
    print("sim_bridge benchmark (10 Hz control, 240 Hz physics, 1 thread)")
    print("  (state-only and camera rows: random actions, the arm pushing into the table and objects)")
    print(f"  state-only : {state['steps_per_s_wall']:7.0f} steps/s wall, {state['steps_per_s_cpu']:7.0f} steps/s CPU "
          f"({state['ms_per_step_cpu']:.2f} ms/step; raw physics {state['raw_physics_ms_per_step_cpu']:.2f} ms, "
          f"x{state['overhead_ratio_vs_raw_physics']:.2f})")
    print(f"  camera 96px: {cam['steps_per_s_wall']:7.0f} steps/s wall, {cam['steps_per_s_cpu']:7.0f} steps/s CPU "
          f"({cam['ms_per_step_cpu']:.2f} ms/step)")
    print(f"  reset      : {state['reset_ms_cpu']:.2f} ms CPU")
    print(f"  render 96px: low-poly {render['low_poly_96px_ms_cpu']:.2f} ms, original meshes {render['original_meshes_96px_ms_cpu']:.2f} ms "
          f"(x{render['original_over_low_poly_96px']:.1f})")
    print(f"  expert     : {100 * expert['success_rate']:.1f}% of {expert['episodes']} episodes "
          f"(95% CI {100 * expert['success_ci95'][0]:.1f}-{100 * expert['success_ci95'][1]:.1f}), worst pair "
          f"{100 * expert['min_pair_rate']:.0f}%")
    print(f"  episode    : median {expert['episode_wall_s_median']:.3f} s wall, p90 {expert['episode_wall_s_p90']:.3f} s, "
          f"max {expert['episode_wall_s_max']:.3f} s, median {expert['episode_steps_median']:.0f} steps, "
          f"{expert['expert_steps_per_s_cpu']:.0f} steps/s CPU")
    for k, v in res["targets"].items():
        print(f"  target {k:36s} {'met' if v else 'MISSED'}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
