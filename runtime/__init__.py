"""qempc runtime: the online side of the explicit approximate MPC.

Modules (import what you need; importing the package imports nothing else):

- :mod:`runtime.tree`: the tree artifact format and its evaluator;
- :mod:`runtime.controllers`: ``Controller`` base, ``Decision``,
  ``ExplicitController``, the lazy name registry, ``load_tree`` (verified);
- :mod:`runtime.estimator`: the velocity Kalman filter;
- :mod:`runtime.state`, :mod:`runtime.watchdog`: extended state, modes,
  fault bits, message freshness;
- :mod:`runtime.loop`: the real-time control loop (``ControlLoop``);
- :mod:`runtime.rt`: optional real-time process settings;
- :mod:`runtime.cyclelog`, :mod:`runtime.metrics`, :mod:`runtime.plots`:
  records, metrics and plots of runs;
- :mod:`runtime.profiles`, :mod:`runtime.hil`: reference profiles and the
  hardware-in-the-loop harness (the only module that uses the plant emulator,
  lazily);
- :mod:`runtime.cli`: ``qempc-runtime`` (also ``python -m runtime``).

The runtime imports only ``dbc``, python-can, cantools and numpy (matplotlib
lazily for plots); never ``plant_emulator`` or ``partition_tools`` on the
control path.
"""

__version__ = "0.1.0"
