"""``python -m jaxforge.calibrate``: see :mod:`jaxforge.calibrate.cli`."""

import sys

from jaxforge.calibrate.cli import main

sys.exit(main())
