"""partition_tools: the offline side -- the quantized NMPC problem, its exact solver and the
explicit controller (paper Algorithm 1) built from it.

==============================  ==========================================================
module                          concern
==============================  ==========================================================
``problem``                     the generic problem P2 (:class:`Problem`), kernel signatures,
                                the reader of ``[plant]`` / ``[problem]``
``problems``                    the instances (``clutch``, ``double_integrator``) and the
                                dispatch on ``[problem] name`` (``load_problem``)
``bnb``, ``nip``,               exact branch and bound: shared compiled blocks, the point
``procedure2``, ``solver``      solver, Procedures 2/3, the facade (``solver.warmup``)
``points``, ``algorithm``       Procedure 1 (point sets), Algorithm 1's per-box decisions
``build_config``, ``workers``,  a build: its config, the executor tasks, nodes and point
``build_state``,                cache, checkpoints, the wave loop (``builder.build``)
``checkpoint``, ``builder``
``validate``, ``plot``,         checking, drawing and exporting a tree artifact
``export_c``
``compress``                    merging sibling regions with the same first move and
                                feasible flag (the runtime's view) before shipping
``exact_controller``,           the online baselines ``exact`` and ``minlp`` (registered as
``minlp_controller``,           ``qempc.controllers`` entry points), their shared helpers and
``controller_support``,         the model on CasADi symbols
``symbolic_model``
``cli``                         ``qempc-partition``
``errors``                      ``PartitionToolsError`` and its subclasses
==============================  ==========================================================

Dependencies: ``qempc``, ``dbc``, ``plant_emulator`` (physics, parameters),
``runtime`` (the tree artifact, errors, the controller base class); never ``hil``.
"""
