"""Plug-in factories that fail, for ``tests/sim_bridge/test_factory_failures.py``; a worker process
imports them by name (``failing_plugins:make_...``), with the point-mass env of ``tests/pointmass_env.py``."""

from __future__ import annotations

import numpy as np


def make_scripted_policy(noise: float = 0.0):
    """Takes no ``ckpt``: ``--policy-arg ckpt=...`` fails on the signature, which the parent reads."""
    from pointmass_env import make_oracle

    return make_oracle()


def make_policy_that_raises(**kwargs):
    """Takes any argument (the signature check passes) and raises when called: in every worker."""
    raise TypeError("make_scripted_policy() got an unexpected keyword argument 'ckpt'")


def make_policy_that_is_none(**kwargs):
    return None


def make_env_that_raises(**kwargs):
    raise RuntimeError("the arm is not there")


def make_demonstrator_that_raises(env, **kwargs):
    raise KeyError("gripper")


class Unpicklable(Exception):
    """An error whose pickled form does not unpickle (two arguments in, one text out), as
    MemoryRejected's was: a worker's job raising it once hung the pool's parent."""

    def __init__(self, what: str, why: str):
        super().__init__(f"{what}: {why}")


class PolicyThatFailsToAct:
    def reset(self, task, task_tokens):
        pass

    def act(self, obs) -> np.ndarray:
        raise Unpicklable("act", "the camera froze")


def make_policy_that_fails_to_act(**kwargs):
    return PolicyThatFailsToAct()
