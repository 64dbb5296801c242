"""``python -m dpdjax.baselines``: see :mod:`dpdjax.baselines.command`."""

import sys

from dpdjax.baselines.command import main

sys.exit(main())
