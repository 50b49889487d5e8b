"""The test bench: plant emulator, runtime and reference player on one bus.

Modules:

- :mod:`hil.rig`: ``RunOptions`` (what to run), ``Setup`` (what it resolves to),
  ``Rig`` (plant + control loop + TCU player, each on its own bus);
- :mod:`hil.drivers`: how time passes: ``LockstepDriver`` (the plant's
  ``LockstepClock``) and ``RealtimeDriver`` (``RealtimeClock`` and threads);
- :mod:`hil.run`: ``run_hil`` (one run: rig, driver, recorded files, metrics, plots);
- :mod:`hil.profiles`: reference profiles (built-in, files, seeded random);
- :mod:`hil.player`: the TCU reference player;
- :mod:`hil.recorder`: the cycle record with ``PlantTruth`` joined, ``load_run``;
- :mod:`hil.metrics`, :mod:`hil.evaluation`: metrics of a run from its recorded data;
- :mod:`hil.compare`: the one comparison pipeline (``run_compare``), against
  :mod:`hil.exact` (the offline solver at the recorded states); :mod:`hil.report`
  writes ``comparison.md``, :mod:`hil.plots` the figures;
- :mod:`hil.cli`: ``qempc-hil`` (``run``, ``compare``, ``play``, ``metrics``; also ``python -m hil``).

Nothing imports ``hil``; it may use every other package.
"""
