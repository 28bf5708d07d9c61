"""skillmemo.sim_bridge: the pybullet UR5e tabletop suite (the ``sim`` extra).

* :mod:`.env`        ``TabletopEnv`` / ``TabletopConfig``: UR5e (airo-models) + parallel gripper,
                     "put X in/on Y" with distractors, 240 Hz physics, 10 Hz delta-pose control;
                     implements ``skillmemo.protocol.contracts.ManipulationEnv``
* :mod:`.tasks`      vocabularies (``OBJECTS``, ``RECEPTACLES``, ``TOKEN_VOCAB_SIZES``), ``Task``,
                     the paper's splits (``SPLITS``), and the disjoint seed ranges
* :mod:`.scene`      procedural objects and receptacles, layouts, the physical success predicate
* :mod:`.robot`      the assembled UR5e + gripper URDF
* :mod:`.expert`     ``ScriptedExpert`` (a ``skillmemo.protocol.contracts.Policy``), ``scripted_expert(env)``
* :mod:`.policy_api` policies, environments and demonstrators as ``module:factory`` plug-ins
                     (one rollout loop for all: ``skillmemo.protocol.rollout.run_episode``)
* :mod:`.collect`    demos to MCAP (any env and demonstrator);  :mod:`.evaluate` success rates with Wilson CIs
* :mod:`.viz`        Rerun ``.rrd`` recordings;  :mod:`.cli` ``skillmemo-sim collect|eval|view``
* :mod:`._pybullet`  the pybullet import, without its build-time line on stderr

The study that uses all of this (training, banks, evaluation, report, fleet) is
:mod:`skillmemo.study`, one layer up.

Nothing here is imported eagerly: ``import skillmemo.sim_bridge`` works without pybullet, and
:mod:`.tasks` needs only numpy.
"""
