"""skillmemo.sim_bridge: the pybullet UR5e tabletop suite (the ``sim`` extra).

* :mod:`.env`        ``TabletopEnv`` / ``TabletopConfig``: UR5e (airo-models) + parallel gripper,
                     "put X in/on Y" with distractors, 240 Hz physics, 10 Hz delta-pose control;
                     implements ``skillmemo.policy_client.env.ManipulationEnv``
* :mod:`.tasks`      vocabularies (``OBJECTS``, ``RECEPTACLES``, ``TOKEN_VOCAB_SIZES``), ``Task``,
                     the paper's splits (``SPLITS``), and the disjoint seed ranges
* :mod:`.scene`      procedural objects and receptacles, layouts, the physical success predicate
* :mod:`.robot`      the assembled UR5e + gripper URDF
* :mod:`.expert`     ``ScriptedExpert`` (a :class:`.policy_api.Policy`)
* :mod:`.policy_api` the ``Policy`` protocol and the ``module:factory`` loader
* :mod:`.rollout`    one episode -> ``skillmemo.protocol.episodes.Episode``
* :mod:`.collect`    expert demos to MCAP;  :mod:`.evaluate` success rates with Wilson CIs
* :mod:`.viz`        Rerun ``.rrd`` recordings;  :mod:`.cli` ``skillmemo-sim collect|eval|view``
* :mod:`._pybullet`  the pybullet import, without its build-time line on stderr

The study that uses all of this (training, banks, evaluation, report, fleet) is
:mod:`skillmemo.study`, one layer up.

Nothing here is imported eagerly: ``import skillmemo.sim_bridge`` works without pybullet, and
:mod:`.tasks` needs only numpy.
"""
