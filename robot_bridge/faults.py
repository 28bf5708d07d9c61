"""Faults as typed data: what an arm or the env noticed, with the short reason the episode log
records and the exit status ``skillmemo-robot`` gives for it.

``ArmFault`` is raised by an arm's ``state()``, ``servo()`` or ``kick_watchdog()`` when the
controller cannot take commands (the servo loop catches it, stops the arm and ends the episode
with ``info["safety"] = str(fault)``); ``EnvFault`` by the env's ``reset()`` when an episode
cannot start (a protective stop still set, the control script not running, the TCP outside the
limits, no perception).  ``str()`` of either is ``"<reason>: <detail>"``.

Reasons (``ArmFault.reason``)::

    program_stopped    the control script is not running (the pendant's stop, the RTDE watchdog, an error)
    controller_silent  no data from the controller within the bound (2 servo periods + the RTDE watchdog's period)
    robot_mode         the robot is not in RUNNING mode (powered off, idle, booting)
    safety_mode        a safety mode other than normal or reduced, not covered by the stop bits
    command_refused    the controller did not take a servo command or a watchdog kick (and the state says no more)
    script_not_started the controller took ur-rtde's control script and never ran it
    remote_control     the pendant is not in remote control mode (ur-rtde refuses to start)
    call_timeout       an ur-rtde call did not return within its deadline (the interface is abandoned)
    gripper            the gripper did not answer within its deadline
    closed             a command after close()

Exit statuses of ``skillmemo-robot`` (README, docs/robot_guide.md): 0 done, 1 refused by the
memory, 2 bad usage or a bad value (an unknown env or arm key included), 3 no server (memd or
the arm's controller unreachable), 4 the arm faulted (a stop, the control script not running or
never starting, a silent controller), 130 Ctrl-C, 143 SIGTERM.
"""

from __future__ import annotations

EXIT_ARM_FAULT = 4
EXIT_NO_SERVER = 3
EXIT_USAGE = 2


class ArmFault(RuntimeError):
    """The arm cannot take commands; ``reason`` is one of the module docstring's codes (or a stop
    read from the safety bits: ``protective_stop``, ``emergency_stop``, ``fault``); ``refused``:
    raised because the controller did not take a command the caller sent."""

    def __init__(self, reason: str, detail: str = "", *, refused: bool = False):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail, self.refused = reason, detail, refused


class EnvFault(RuntimeError):
    """An episode cannot start or go on; ``reason`` as ArmFault's, or ``safety``, ``workspace``, ``perception``."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail = reason, detail
