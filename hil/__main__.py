"""``python -m hil``: the ``qempc-hil`` command line."""
import sys

from .cli import main

sys.exit(main())
