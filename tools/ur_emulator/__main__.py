"""``python -m fasm.ur_emulator --robot-ip 127.0.0.2 ...``: one emulated UR controller (see :mod:`fasm.ur_emulator`)."""

import sys

from fasm.ur_emulator.process import main

sys.exit(main())
