"""``python -m pwmctl`` runs the command line."""

import sys

from pwmctl.cli import main

sys.exit(main())
