"""qempc: the foundation every package of the project builds on.

Nothing here knows about CAN, physics or trees; it holds what the packages
share so that each fact lives once:

- :mod:`qempc.errors`: ``QempcError``, the root of every package's exception
  hierarchy (``dbc``, ``plant_emulator``, ``runtime``, ``partition_tools``,
  ``hil``), and ``ConfigError``, the root of every configuration error;
- :mod:`qempc.tomlconf`: the one strict TOML reader (``read_toml``, ``Table``);
- :mod:`qempc.paths`: where the shipped configs and trees are;
- :mod:`qempc.cli`: argument types, exit codes and the error-to-exit-status
  mapping shared by the three command-line tools.

Dependencies point one way: ``qempc`` <- ``dbc`` <- ``plant_emulator``,
``runtime`` <- ``partition_tools`` <- ``hil``.
"""
from .errors import ConfigError, QempcError

__all__ = ["ConfigError", "QempcError"]
