"""qempc runtime: what runs on the vehicle (the online side of the explicit approximate MPC).

Modules (import what you need; importing the package imports nothing else):

- :mod:`runtime.tree`: the tree artifact format and its evaluator, with its checks
  (:mod:`runtime.tree_checks`), the generated lookup (:mod:`runtime.lookup`), the hashes
  (:mod:`runtime.hashing`) and the ``.npz`` file I/O (:mod:`runtime.tree_io`);
  :mod:`runtime.artifact`: loading an artifact verified against the problem;
- :mod:`runtime.registry`: the one plug-in registry helper (entry points or ``"module:Class"``);
  :mod:`runtime.controllers`: ``Controller`` base, ``Decision``,
  ``ExplicitController``, the controller registry (group ``qempc.controllers``);
  :mod:`runtime.relay`: the relay baseline controller;
- :mod:`runtime.config`: the problem file and the runtime settings;
  :mod:`runtime.contract`: message names, valve and mode values from the DBC;
- :mod:`runtime.estimator`: the velocity Kalman filter;
  :mod:`runtime.predictor`: valve-delay compensation (the design model over the
  valve delay, from the entry-point group ``qempc.predictors``);
- :mod:`runtime.state`, :mod:`runtime.watchdog`: frame store, extended state, the
  decision pipeline (decide, resolve, settling, recovery, in that order),
  message freshness and the E2E check;
  :mod:`runtime.plausibility`: stroke, rate, pressure and stuck-sensor checks;
  :mod:`runtime.recovery`: the action that drives an infeasible state back;
- :mod:`runtime.loop`: the real-time control loop (``ControlLoop``), sending
  through :mod:`runtime.sender`;
- :mod:`runtime.cyclelog`: the per-cycle record (``CycleRow``, ``CycleLog``);
  the log files themselves (clock, crash-safe rotation, bus log, sinks) are
  :mod:`qempc.logfiles` and :mod:`qempc.logsinks`, shared with the plant emulator;
  :mod:`runtime.status`: the status line of ``qempc-runtime run``;
  :mod:`runtime.stats`: running percentiles; :mod:`runtime.jsonsafe`: JSON output;
- :mod:`runtime.rt`: optional real-time process settings;
- :mod:`runtime.bus`: the CAN bus from python-can's arguments;
  :mod:`runtime.cli`: ``qempc-runtime`` (``run``, ``check``, ``files``; also ``python -m runtime``).

The runtime imports only ``qempc``, ``dbc``, python-can, cantools, numpy and
the standard library; optional controllers and the predictor are loaded by name
only when selected.
"""

__version__ = "0.1.0"
