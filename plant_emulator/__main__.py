"""``python -m plant_emulator``: the same as the ``qempc-plant`` console script."""
import sys

from .cli import main

sys.exit(main())
