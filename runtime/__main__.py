"""``python -m runtime``: the ``qempc-runtime`` command line."""
import sys

from .cli import main

sys.exit(main())
