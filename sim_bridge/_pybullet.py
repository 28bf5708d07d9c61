"""Import pybullet without its "pybullet build time: ..." line on stderr (printed from C at import)."""

from __future__ import annotations

import os
import sys


def import_pybullet():
    mod = sys.modules.get("pybullet")
    if mod is not None:
        return mod
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet

        try:  # flush C's stdio buffers into /dev/null before restoring fd 2
            import ctypes

            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):
            pass
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet
