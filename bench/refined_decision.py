"""Decision time of the ``refined`` controller beside the explicit lookup and exact NMPC; prints JSON.

The three controllers of a preview comparison, timed side by side in one run at the same states:

- ``explicit``: :class:`runtime.controllers.ExplicitController` (the preview tree, and the
  constant-reference tree where dr = 0; with a trajectory config at the reduced x~);
- ``refined``: :class:`partition_tools.refined_controller.RefinedController` on the same trees
  (the lookups plus the cost check of its candidates); ``candidates``: how many it evaluated
  per state;
- ``exact``: :class:`partition_tools.exact_controller.ExactController`, cold (no warm start:
  the states are not consecutive), at ``--exact-states`` of the states.

States: the x~ the loop gave the controller in HIL cycle records (``--cycles``, as
``bench/tree_lookup.py``), or ``--states`` points drawn uniformly from the tree's box.
Per controller: the per-state median of ``--repeat`` calls (``time_calls`` of
``bench/run_all.py``), p50/p99/max/mean [us]; ``ratios``: p50 of refined / explicit and
exact / refined. ``refined`` is reset before every call, so the shifted sequence of a
previous state is never a candidate (one candidate fewer than in a loop).

Usage::

    .venv/bin/python bench/refined_decision.py [--tree trees/clutch-preview.npz]
        [--config configs/clutch-preview.toml | configs/clutch-trajectory.toml] [--constant-tree trees/clutch.npz]
        [--cycles RUN/cycles.csv ...] [--states 1000] [--seed 0] [--repeat 11] [--exact-states 100]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from run_all import pct, ratio, time_calls  # noqa: E402
from tree_lookup import cycle_states  # noqa: E402


def controllers(tree_path: Path, config: Path, constant_tree: Path) -> dict[str, Any]:
    """The explicit, refined and exact controllers of one preview setup."""
    from partition_tools.exact_controller import ExactController
    from partition_tools.problems import load_problem
    from partition_tools.refined_controller import RefinedController
    from runtime.artifact import load_tree
    from runtime.config import load_problem_config
    from runtime.controllers import ControllerContext

    problem_config = load_problem_config(config)
    tree = load_tree(tree_path, problem_config)
    context = ControllerContext(problem=problem_config, tree=tree, options={"constant_tree": str(constant_tree)})
    refined = RefinedController.from_config(context)
    return {"tree": tree, "explicit": refined.explicit, "refined": refined, "n": refined.problem.n_params,
            "exact": ExactController(load_problem(config), warm_start=False)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=ROOT / "trees" / "clutch-preview.npz")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "clutch-preview.toml")
    ap.add_argument("--constant-tree", type=Path, default=ROOT / "trees" / "clutch.npz")
    ap.add_argument("--cycles", type=Path, nargs="+", default=[], metavar="CSV")
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--exact-states", type=int, default=100)
    args = ap.parse_args(argv)

    c = controllers(args.tree, args.config, args.constant_tree)
    tree = c["tree"]
    refined = c["refined"]
    if args.cycles:
        X, files = cycle_states(args.cycles, c["n"])
        source: Any = {"cycles": files}
    else:
        rng = np.random.default_rng(args.seed)
        lo, hi = refined.problem.box_lo, refined.problem.box_hi
        X = lo + rng.random((args.states, c["n"])) * (hi - lo)
        source = {"uniform": args.states, "seed": args.seed}
    explicit_x = [refined.reduce(x) for x in X.tolist()]     # the trees' x~ (a trajectory reduced)

    def refined_decide(x):
        refined.reset()
        return refined.decide(x)

    times = {"explicit": pct(time_calls(c["explicit"].decide, np.array(explicit_x), args.repeat), 1e6),
             "refined": pct(time_calls(refined_decide, X, args.repeat), 1e6),
             "exact": pct(time_calls(c["exact"].decide, X[:args.exact_states], 1), 1e6)}
    n_cand = [len(refined.candidates(x)) for x in X.tolist()]
    out = {"states": int(len(X)), "source": source, "decision_us": times,
           "candidates": {"mean": float(np.mean(n_cand)), "max": int(np.max(n_cand))},
           "ratios": {"refined_vs_explicit_p50": ratio(times["refined"]["p50"], times["explicit"]["p50"]),
                      "exact_vs_refined_p50": ratio(times["exact"]["p50"], times["refined"]["p50"])},
           "host": {"machine": platform.machine(), "python": platform.python_version(),
                    "load_average": list(os.getloadavg())}}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
