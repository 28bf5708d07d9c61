"""``python -m skillmemo.policy_client``: see :mod:`skillmemo.policy_client.cli`."""

import sys

from .cli import main

sys.exit(main())
