"""``python -m sitl_stubs``: same as ``python -m sitl_stubs.vehicle``."""

import sys

from sitl_stubs.vehicle import main

sys.exit(main())
