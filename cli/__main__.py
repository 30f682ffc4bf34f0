"""`python -m fasm.cli`: the `fasm` command, as the stack launches its services."""

import sys

from fasm.cli import main

sys.exit(main())
