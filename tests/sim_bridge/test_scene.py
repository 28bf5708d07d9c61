"""Success predicates (placed, not placed, dropped beside, held, moving), layouts and geometry limits."""

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from skillmemo.sim_bridge.env import TabletopEnv  # noqa: E402
from skillmemo.sim_bridge.scene import (  # noqa: E402
    FINGER_SWEEP,
    MAX_COMPOUND_SHAPES,
    OBJECT_SPECS,
    RECEPTACLE_SPECS,
    receptacle_shapes,
    sample_layout,
)
from skillmemo.sim_bridge.tasks import ALL_PAIRS, OBJECTS, RECEPTACLES  # noqa: E402


def _env(task, **kw):
    return TabletopEnv(task=task, **kw)


def _drop(env, obj, xy, above):
    """Put ``obj`` just above height ``above`` at ``xy`` and let it settle for a second."""
    env.place_object(obj, [xy[0], xy[1], above + OBJECT_SPECS[obj].half_height + 0.01])
    env.settle(1.0)


@pytest.mark.parametrize("obj, rec", [("strawberry", "bowl"), ("butter", "pot"), ("lemon", "plate"), ("chip_bucket", "table")])
def test_placed_inside_or_on_counts(obj, rec):
    env = _env(f"{obj}->{rec}")
    try:
        env.reset(11)
        assert not env.placement().success  # starts on the table, away from the receptacle
        spec = RECEPTACLE_SPECS[rec]
        _drop(env, obj, env.receptacle_xy(rec), spec.support_z)
        pl = env.placement()
        assert pl.placed and pl.released and pl.at_rest and pl.success, pl
    finally:
        env.close()


@pytest.mark.parametrize("obj, rec", [("strawberry", "bowl"), ("butter", "plate"), ("corn", "pot"), ("lemon", "table")])
def test_dropped_beside_the_receptacle_does_not_count(obj, rec):
    env = _env(f"{obj}->{rec}", n_distractor_objects=0, n_distractor_receptacles=0)
    try:
        env.reset(12)
        xy = env.receptacle_xy(rec)
        spec = RECEPTACLE_SPECS[rec]
        # just outside the footprint, on the side facing the robot's base or away, whichever is on the table
        d = spec.footprint + OBJECT_SPECS[obj].footprint + 0.01
        direction = -xy / np.linalg.norm(xy)
        _drop(env, obj, xy + d * direction, 0.0)
        pl = env.placement()
        assert pl.released and pl.at_rest and pl.touching_table
        assert not pl.placed and not pl.success, pl
    finally:
        env.close()


def test_other_receptacle_does_not_count():
    env = _env("strawberry->bowl", n_distractor_receptacles=3)
    try:
        env.reset(13)
        _drop(env, "strawberry", env.receptacle_xy("pot"), RECEPTACLE_SPECS["pot"].support_z)
        assert env.placement("strawberry", "pot").success
        assert not env.placement().success  # the task asked for the bowl
    finally:
        env.close()


def test_object_still_held_or_moving_does_not_count():
    env = _env("strawberry->bowl", n_distractor_objects=0)
    try:
        env.reset(14)
        _drop(env, "strawberry", env.receptacle_xy("bowl"), RECEPTACLE_SPECS["bowl"].support_z)
        assert env.placement().success
        # moving: give it a kick and look at once
        env._pb.resetBaseVelocity(env.objects["strawberry"], [0.3, 0, 0], [0, 0, 0], physicsClientId=env.client)
        pl = env.placement()
        assert not pl.at_rest and not pl.success
    finally:
        env.close()


def test_layouts_random_by_seed_and_non_overlapping():
    seen = set()
    for seed in range(60):
        task = ALL_PAIRS[seed % len(ALL_PAIRS)]
        lay = sample_layout(np.random.default_rng(seed), task.obj, task.receptacle, 2, 2)
        assert task.obj in lay.objects and task.receptacle in lay.receptacles
        items = [(xy[:2], OBJECT_SPECS[n].footprint, max(FINGER_SWEEP, OBJECT_SPECS[n].footprint)) for n, xy in lay.objects.items()]
        items += [(xy, RECEPTACLE_SPECS[n].footprint, RECEPTACLE_SPECS[n].footprint) for n, xy in lay.receptacles.items()]
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                (a, ra, sa), (b, rb, sb) = items[i], items[j]
                assert math.dist(a, b) >= max(sa + rb, ra + sb)  # no neighbour where the open fingers go
        seen.add(tuple(sorted(lay.objects)))
        again = sample_layout(np.random.default_rng(seed), task.obj, task.receptacle, 2, 2)
        assert again == lay
    assert len(seen) > 5  # distractors vary with the seed


def test_compound_shapes_fit_pybullet_limit():
    for name in RECEPTACLES:
        assert len(receptacle_shapes(RECEPTACLE_SPECS[name])) <= MAX_COMPOUND_SHAPES


def test_no_dummy_link_weighs_a_kilogram():
    env = _env("corn->pot")
    try:
        p = env._pb
        for i in range(p.getNumJoints(env.robot, physicsClientId=env.client)):
            mass = p.getDynamicsInfo(env.robot, i, physicsClientId=env.client)[0]
            name = p.getJointInfo(env.robot, i, physicsClientId=env.client)[12].decode()
            assert mass != 1.0, f"link {name} got pybullet's default 1 kg"
        for o in OBJECTS:
            assert abs(p.getDynamicsInfo(env.objects[o], -1, physicsClientId=env.client)[0] - OBJECT_SPECS[o].mass) < 1e-9
    finally:
        env.close()
