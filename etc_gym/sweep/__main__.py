"""``python -m etc_gym.sweep``."""

import sys

from etc_gym.sweep.cli import main

sys.exit(main())
