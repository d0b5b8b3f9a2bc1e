"""``python -m train.demo [--quick] [--out DIR] [--set key=value …]``: the flags of ``invoke demo``."""

import sys

from train.demo.run import main

sys.exit(main())
