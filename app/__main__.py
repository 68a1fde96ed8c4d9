"""`python -m app`: the `isr-teleop` command line."""

import sys

from app.frontends.cli import main

sys.exit(main())
