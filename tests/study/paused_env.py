"""The tabletop, paused in one episode: a test's way to stop a command mid-episode after its
first chunk was planned (and its memory retrieved), not by luck of timing.

``--env-factory paused_env:make --env-arg pause_episode=2 --env-arg marker='"/tmp/m"'``: the
third episode's first step writes ``marker`` and then sleeps (a signal's KeyboardInterrupt
ends the sleep), so a signal sent once the marker exists lands inside that episode.
"""

from __future__ import annotations

import time
from pathlib import Path

from skillmemo.sim_bridge.env import TabletopEnv


class PausedTabletop(TabletopEnv):
    def __init__(self, pause_episode: int, marker: str, pause_s: float = 600.0, **overrides):
        super().__init__(**overrides)
        self._pause_episode, self._marker, self._pause_s = int(pause_episode), Path(marker), float(pause_s)
        self._episode = -1

    def reset(self, seed=None, options=None):
        self._episode += 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if self._episode == self._pause_episode and not self._marker.exists():
            self._marker.write_text(str(self._episode))  # the chunk holding this action was planned
            time.sleep(self._pause_s)
        return super().step(action)


def make(**kwargs) -> PausedTabletop:
    return PausedTabletop(**kwargs)
