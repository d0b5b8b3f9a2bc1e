"""``python -m train.demo [--quick] [key=value …]``."""

import sys

from train.demo.run import main

sys.exit(main())
