"""`python -m phasematch ...` (and `torchrun -m phasematch train ...`): the command line."""

import sys

from phasematch.cli import main

sys.exit(main())
