"""``python3 -m myoforge``: the same as the ``myoforge`` command."""
import sys

from myoforge.cli import main

sys.exit(main())
