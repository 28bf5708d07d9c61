"""The chaos tests load their drills from bench/chaos/ with the helper in _load.py."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
