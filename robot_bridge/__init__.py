"""skillmemo.robot_bridge: a UR5e (real over ur-rtde, or the pybullet one) behind the env contract.

* :mod:`.safety`       ``SafetyLimits`` / ``SafetyFilter``: the limits every servo command meets
* :mod:`.servo`        ``ServoLoop``: the arm servoed in its own thread at its rate, through the filter
* :mod:`.planner`      ``AsyncPlanner``: plans the next chunk while the current one executes
* :mod:`.observation`  perception frames over Zenoh, staleness, the tabletop observation vector
* :mod:`.env`          ``UR5eEnv``: arm backend + safety + loop + observation source (``--env-factory ur5e``)
* :mod:`.ur_rtde`      ``URRtdeArm``: ur-rtde 1.6.5 (the ``robot`` extra), connection under a deadline
* :mod:`.gripper`      ``RobotiqGripper``: the Robotiq 2F-85 through its URCap's socket (port 63352)
* :mod:`.lerobot_dataset`  LeRobotDataset v3.0 in and out (``skillmemo-lerobot``, the ``lerobot`` extra)

Imports only :mod:`skillmemo.protocol` (the arm contract is ``protocol/arm.py``); the pybullet
arm lives in ``sim_bridge/arm.py`` and is loaded by name.  Nothing is imported eagerly.
"""
