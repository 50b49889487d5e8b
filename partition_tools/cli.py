"""``qempc-partition``: build, inspect, validate, compress, plot and export explicit MPC trees.

Each subcommand is a thin layer over a library function:

* ``build``     -> :func:`partition_tools.builder.build`
* ``inspect``   -> :func:`partition_tools.summary.tree_summary`
* ``validate``  -> :func:`partition_tools.validate.validate_tree`
* ``compress``  -> :func:`partition_tools.compress.compress`
* ``plot``      -> :func:`partition_tools.plot.plot_slice` (``--show first-move``) /
  :func:`partition_tools.plot.plot_error` (``--show error``)
* ``export-c``  -> :func:`partition_tools.export_c.export_c`
* ``simulate``  -> :func:`partition_tools.simulate.simulate_controllers` (closed loop without CAN),
  :func:`partition_tools.simulate_plot.plot_simulation`
* ``keygen``    -> :func:`runtime.signing.generate_key_pair`
* ``sign``      -> :meth:`runtime.tree.TreeArtifact.sign` (``build --sign-key`` signs what it writes)

Argument types, logging and the mapping of errors to exit status are
:mod:`qempc.cli`'s: bad arguments, configs or artifacts print one line
``qempc-partition: error: ...`` and exit with status 2; OS failures 1; an
interrupted build 130 (with the command that resumes it); a closed pipe
(``qempc-partition inspect TREE | head -1``) ends quietly. ``--debug`` (before the
subcommand) prints an error's full traceback too.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from qempc.cli import (EXIT_INTERRUPTED, EXIT_OK, HelpFormatter, UsageError, add_verbosity, count,
                       int_at_least, non_negative_float, positive_float, run_command, seed, setup_logging,
                       verbosity_anywhere)
from runtime.tree import TreeArtifact

PROG = "qempc-partition"


def _parse_set(items: Sequence[str]) -> list[tuple[str, str, Any]]:
    """``TABLE.KEY=VALUE`` (VALUE in TOML syntax) -> (table, key, value)."""
    from .build_config import TABLES

    out = []
    for item in items:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise UsageError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. builder.max_depth=12")
        lhs, rhs = item.split("=", 1)
        table, key = lhs.strip().split(".", 1)
        if table not in TABLES:
            raise UsageError(f"--set {item!r}: table must be plant, problem, tolerance or builder")
        try:
            value = tomllib.loads(f"v = {rhs.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise UsageError(f"--set {item!r}: {rhs!r} is not a TOML value (strings need quotes)") from None
        out.append((table, key.strip(), value))
    return out


def _config(path: str, sets: Sequence[str] = ()):
    """The :class:`BuildConfig` of ``path`` with the ``--set`` overrides applied."""
    from .build_config import BuildConfig

    cfg = BuildConfig.from_toml(path)
    changes: dict[str, dict] = {}
    for table, key, value in _parse_set(sets):
        changes.setdefault(table, dict(getattr(cfg, table)))[key] = value
    return cfg.replace(**changes) if changes else cfg


# --------------------------------------------------------------------------- commands
def cmd_build(args: argparse.Namespace) -> int:
    """Run Algorithm 1 and write the artifact; an interrupt says how to resume."""
    from .builder import build, default_checkpoint
    from .summary import tree_summary

    cfg = _config(args.config, args.set)
    key = _signing_key(args.sign_key)
    final = Path(args.out)
    out = full_tree_path(final) if args.compress else final
    ckpt = Path(args.checkpoint) if args.checkpoint else default_checkpoint(out)
    if not args.resume and ckpt.exists():
        print(f"{PROG}: note: overwriting the old checkpoint {ckpt} (use --resume to continue it)",
              file=sys.stderr)
    t0 = time.perf_counter()
    try:
        with _executor(args.scheduler) as (executor, n_workers):
            tree = build(cfg, out=out, resume=args.resume, checkpoint=ckpt, executor=executor,
                         workers=n_workers if executor is not None else args.workers,
                         wave_size=args.wave_size, chunk_points=args.chunk_points,
                         checkpoint_interval=args.checkpoint_interval, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; continue from the last checkpoint with: "
              f"{PROG} build --config {args.config} --out {args.out} --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    s = tree_summary(tree)
    if key is not None:
        tree.sign(key, out)
    print(f"wrote {out}: {s['regions']} regions ({s['feasible_regions']} feasible, "
          f"{s['within_tolerance_regions']} within tolerance), depth {s['depth']}, "
          f"{time.perf_counter() - t0:.1f} s" + _signed_note(key))
    if args.compress:
        from .compress import compress

        small, st = compress(tree)
        if key is not None:
            small.sign(key, final)
        else:
            small.save(final)
        print(f"wrote {final}: compressed {st.regions_before} -> {st.regions_after} regions, "
              f"depth {st.depth_after} (validate the full tree {out} for the K_0 figures)" + _signed_note(key))
    return EXIT_OK


def _signing_key(path: str | None):
    """The :class:`runtime.signing.SigningKey` of ``--sign-key`` (None without), read before any work."""
    if path is None:
        return None
    from runtime.signing import SigningKey

    return SigningKey(path)


def _signed_note(key) -> str:
    return "" if key is None else f", signed by key {key.key_id}"


def cmd_keygen(args: argparse.Namespace) -> int:
    """Write a new Ed25519 key pair for signing trees."""
    from runtime.signing import generate_key_pair

    secret, public, kid = generate_key_pair(args.out, args.public)
    print(f"wrote the secret key {secret} (mode 0600; keep it out of the repository) and the public "
          f"key {public} (give it to the runtime: qempc-runtime run --trusted-key {public}); key id {kid}")
    return EXIT_OK


def cmd_sign(args: argparse.Namespace) -> int:
    """Sign a tree artifact (in place, or to --out)."""
    key = _signing_key(args.key)
    tree = TreeArtifact.load(args.tree)
    out = Path(args.out) if args.out else Path(args.tree)
    tree.sign(key, out)
    print(f"wrote {out}: signed by key {key.key_id} (checksum {tree.checksum[:16]}...)")
    return EXIT_OK


@contextlib.contextmanager
def _executor(scheduler: str | None):
    """(executor, workers) of ``--scheduler`` (a dask cluster), or (None, None): the process pool."""
    if scheduler is None:
        yield None, None
        return
    from .cluster import dask_executor

    with dask_executor(scheduler) as pair:
        yield pair


def full_tree_path(out: Path) -> Path:
    """Where ``build --compress`` keeps the uncompressed tree: ``NAME-full.npz`` beside ``out``."""
    return out.with_name(f"{out.stem}-full{out.suffix or '.npz'}")


def cmd_inspect(args: argparse.Namespace) -> int:
    """Print the artifact's summary (text or JSON)."""
    from .summary import tree_summary

    s = tree_summary(TreeArtifact.load(args.tree))
    s["path"] = str(args.tree)
    s["size_bytes"] = Path(args.tree).stat().st_size
    comp = s["stats"].get("compressed")
    s["compressed"] = comp if isinstance(comp, dict) else None
    if args.json:
        print(json.dumps(s, indent=2, sort_keys=True))
        return EXIT_OK
    names = [f"{n} [{u}]" for n, u in zip(s["param_names"], s["param_units"])]
    print(f"{s['path']}: {s['size_bytes']} bytes, schema {s['schema_version']}")
    print(f"  regions            {s['regions']} ({s['feasible_regions']} feasible, "
          f"{s['infeasible_regions']} infeasible)")
    print(f"  within tolerance   {s['within_tolerance_regions']} (above: {s['above_tolerance_regions']}, "
          f"no common sequence: {s['no_common_sequence_regions']}, boundary: {s['boundary_regions']})")
    print(f"  depth              {s['depth']} comparisons worst case (mean {s['mean_leaf_depth']:.2f})")
    print(f"  first move         {s['regions_by_first_move']}")
    print(f"  parameters         {', '.join(names)}")
    print(f"  box X              {s['box_lo']} .. {s['box_hi']}")
    coords = s["coordinates"]
    if coords is not None:
        print(f"  coordinates        {coords['name']} [{coords['unit']}] = {coords['description']} "
              f"({coords['knots']} knots); splits in {coords['partition_box'][0]} .. "
              f"{coords['partition_box'][1]}")
    print(f"  levels / horizon   {s['levels']} / {s['horizon']}")
    print(f"  problem hash       {s['problem_hash']}")
    print(f"  settings hash      {s['settings_hash']}")
    print(f"  build time         {s['build_time_s']} s")
    refit = s["stats"].get("refit")
    if isinstance(refit, dict):
        print(f"  leaf_fit focus     {refit.get('changed')} of {refit.get('leaves')} tube leaves above "
              f"tolerance refitted ({refit.get('now_ok')} now within tolerance), {refit.get('time_s')} s")
    comp = s["compressed"]
    if comp:
        print(f"  compressed         from {comp['from_checksum']} ({comp['regions_before']} -> "
              f"{comp['regions']} regions, depth {comp['depth_before']} -> {comp['depth']}; "
              f"merged: same {comp['merge_key']})")
    else:
        print("  compressed         no")
    print(f"  settings           {json.dumps(s['settings'], sort_keys=True)}")
    print("  eps_0 histogram (feasible regions):")
    for b in s["eps_histogram"]:
        hi = "inf" if b["hi"] is None else f"{b['hi']:g}"
        print(f"    [{b['lo']:g}, {hi}): {b['count']}")
    return EXIT_OK


def _print_validation(path: str, res: dict) -> None:
    q = res["error_quantiles"]

    def f(v):
        return "n/a" if v is None else f"{v:.4f}"

    print(f"{path}: {res['samples']} samples (seed {res['seed']}), {res['feasible_points']} feasible for P2"
          + (f"; compressed from {res['compressed_from'][:16]}..." if res["compressed"] else ""))
    print("  of the points where P2 is feasible:")
    print(f"  leaf feasible         {f(res['leaf_feasible_fraction'])}")
    print(f"  first move = u*       {f(res['first_move_equal_fraction'])} (in a feasible leaf)")
    print(f"  K_0 feasible          {f(res['feasible_fraction'])} (P2 and the leaf's K_0 feasible)")
    print(f"  within eps(x)         {f(res['within_tolerance_fraction'])}")
    print(f"  within leaf tolerance {f(res['within_leaf_tolerance_fraction'])}")
    if res["compressed"]:
        print("  (compressed tree: the K_0 figures use the merged leaves' representative sequences; "
              "the first-move figures equal the uncompressed tree's)")
    print("  error J - V*          " + ", ".join(f"{k} {v:.3g}" for k, v in q.items()))
    print(f"  feasible points in infeasible regions: {res['points_in_infeasible_leaves_but_feasible']}")
    print(f"  worst points (first {len(res['worst_points'])}):")
    for w in res["worst_points"]:
        err = "K_0 infeasible" if w["error"] is None else f"error {w['error']:.3g} (eps {w['eps_x']:.3g})"
        print(f"    leaf {w['leaf']}: {err} at " + ", ".join(f"{k}={v:.6g}" for k, v in w["x"].items()))


def cmd_validate(args: argparse.Namespace) -> int:
    """Check the tree against the exact solver at random points (text or JSON report)."""
    from .build_config import BuildConfig
    from .validate import validate_tree

    tree = TreeArtifact.load(args.tree)
    if args.config:
        cfg = _config(args.config)
    else:
        tables = tree.header.get("problem") or {}
        if "problem" not in tables:
            raise UsageError(f"{args.tree}: the tree header has no problem definition; pass --config")
        cfg = BuildConfig.from_mapping(tables, source=f"{args.tree} (header)")
    res = validate_tree(tree, cfg, samples=args.samples, seed=args.seed, workers=args.workers,
                        worst=args.worst)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2, sort_keys=True) + "\n")
    if args.json:
        print(json.dumps(res, indent=2, sort_keys=True))
    else:
        _print_validation(args.tree, res)
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    """Draw a 2-D slice of the partition: the first move, or the error J - V* at samples."""
    from .plot import parse_slice, plot_error, plot_slice, slice_errors, tree_config

    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UsageError("plot needs matplotlib, part of the tools extra: pip install 'qempc[tools]'") from None
    tree = TreeArtifact.load(args.tree)
    fixed = parse_slice(args.slice, tree.partition_names)
    if args.show == "error":
        errors = slice_errors(tree, tree_config(tree, args.config), fixed, samples=args.samples,
                              seed=args.seed, threads=args.workers)
        out = plot_error(tree, fixed, errors, args.out)
        err = errors.error[errors.valid]
        print(f"wrote {out}: {args.samples} samples, {err.size} with an error (max "
              f"{err.max() if err.size else float('nan'):.3g}), "
              f"{int((~errors.leaf_feasible).sum())} in infeasible leaves")
    else:
        out = plot_slice(tree, fixed, args.out)
        print(f"wrote {out}")
    return EXIT_OK


def cmd_export_c(args: argparse.Namespace) -> int:
    """Write the tree as C99 source."""
    from .export_c import export_c

    tree = TreeArtifact.load(args.tree)
    h, c = export_c(tree, args.out, prefix=args.prefix, layout=args.layout)
    print(f"wrote {h} and {c} ({tree.n_leaves} regions, {tree.n_nodes} nodes, depth {tree.depth}, "
          f"{args.layout} layout)")
    return EXIT_OK


def cmd_compress(args: argparse.Namespace) -> int:
    """Merge sibling subtrees with the same first move, feasible and boundary flag; write the result."""
    from .compress import compress

    src, out = Path(args.tree), Path(args.out)
    if out.exists() and src.exists() and out.resolve() == src.resolve():
        raise UsageError(f"--out {args.out} is the input tree; write the compressed tree to another file")
    tree = TreeArtifact.load(src)
    small, st = compress(tree)
    small.save(out)
    if args.json:
        print(json.dumps({"path": str(out), **st.as_dict()}, indent=2, sort_keys=True))
        return EXIT_OK
    print(f"wrote {out}: {st.regions_before} -> {st.regions_after} regions "
          f"({st.feasible_regions_before} -> {st.feasible_regions_after} feasible), "
          f"{st.nodes_before} -> {st.nodes_after} nodes, depth {st.depth_before} -> {st.depth_after}; "
          f"compressed from {st.from_checksum}")
    return EXIT_OK


def named_values(text: str, option: str, names: Sequence[str]) -> dict[str, float]:
    """``"NAME=VALUE,..."`` -> {NAME: float}; the names must be ``names``."""
    out: dict[str, float] = {}
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or key.strip() not in names or number is None:
            raise UsageError(f"{option} {text!r}: expected NAME=VALUE,... with NAME one of {', '.join(names)} "
                             "and VALUE a number (SI)")
        out[key.strip()] = number
    return out


def state_values(text: str, option: str, problem: Any) -> list[float]:
    """``"NAME=VALUE,..."`` giving every design state of ``problem``, in its order.

    :raises qempc.cli.UsageError: a malformed list, an unknown name or a state left out
    """
    values = named_values(text, option, problem.state_names)
    missing = [n for n in problem.state_names if n not in values]
    if missing:
        raise UsageError(f"{option} {text!r}: give every state of {problem.name!r}: missing {', '.join(missing)}")
    return [values[n] for n in problem.state_names]


def cmd_simulate(args: argparse.Namespace) -> int:
    """Closed loop without CAN: controllers against the problem's model; record, metrics, plot."""
    from .problems import load_problem
    from .simulate import Reference, make_controller, simulate_controllers, simulation_report, write_records

    problem = load_problem(args.config)
    reference = Reference.parse(args.profile)
    names = args.controller or (["explicit"] if args.tree else [])
    if not names:
        raise UsageError("simulate: give --tree NPZ (the explicit controller) or --controller NAME")
    if len(set(names)) != len(names):
        raise UsageError(f"simulate: --controller given twice: {names}")
    s0 = state_values(args.s0, "--s0", problem) if args.s0 else None
    noise = named_values(args.noise, "--noise", problem.state_names) if args.noise else None
    if args.noise_seeds > 1 and not noise:
        raise UsageError("--noise-seeds > 1 needs --noise NAME=STD,... (without noise every seed is the same run)")
    controllers = {n: make_controller(problem, n, tree=args.tree) for n in names}
    seeds = list(range(args.noise_seeds))
    runs = simulate_controllers(problem, controllers, reference, args.duration, seeds=seeds, s0=s0,
                                model=args.model, noise=noise)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = simulation_report(problem, runs, profile=args.profile, duration_s=args.duration, model=args.model,
                               noise_std=noise or {}, s0=None if s0 is None else dict(zip(problem.state_names, s0)),
                               tree=args.tree, config=args.config)
    (out / "metrics.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    write_records([r for sr in runs.values() for r in sr.runs], out / "record.csv")
    figure = None
    try:
        from .simulate_plot import plot_simulation
        figure = plot_simulation({n: sr.runs[0] for n, sr in runs.items()}, problem, out / "simulation.png")
    except ImportError:
        print(f"{PROG}: note: no plot (matplotlib is part of the tools extra: pip install 'qempc[tools]')",
              file=sys.stderr)
    print(f"{problem.name}: {len(seeds)} seed(s), {args.duration:g} s ({runs[names[0]].runs[0].metrics.samples} "
          f"samples of {problem.Ts:g} s), {args.model} model, profile {args.profile}")
    for name, sr in runs.items():
        m = sr.metrics
        print(f"  {name:10s} cost {m['cost'].mean:.6g} [{m['cost'].min:.6g}, {m['cost'].max:.6g}], "
              f"violations {int(sum(r.metrics.violations for r in sr.runs))}, switches {m['switches'].mean:.1f}, "
              f"rms(y - r) {m['rms_error'].mean:.4g}, infeasible {int(m['infeasible'].max)}")
    for name, q in report["cost_ratio_vs_exact"].items():
        print(f"  {name} / exact cost: {q['mean']:.4f} [{q['min']:.4f}, {q['max']:.4f}] (same seed)")
    print(f"wrote {out / 'record.csv'}, {out / 'metrics.json'}" + (f", {figure}" if figure else ""))
    return EXIT_OK


# --------------------------------------------------------------------------- parser
def _add_build(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("build", help="build the partition (Algorithm 1) and write the tree artifact",
                       formatter_class=HelpFormatter,
                       description="Run Algorithm 1 on the box X of [problem] with the [tolerance] and "
                                   "[builder] settings of the config; write the .npz tree artifact. "
                                   "The result does not depend on --workers, --wave-size or "
                                   "--chunk-points, nor on interrupting and resuming.")
    b.add_argument("--config", required=True, help="TOML file with [plant], [problem], [tolerance], [builder]")
    b.add_argument("--out", required=True, help="output artifact (.npz)")
    b.add_argument("--workers", type=count, default=None,
                   help="worker processes (default: all cores; 1 = run in this process)")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS|local[:N]",
                   help="run on a dask.distributed cluster: a scheduler address (tcp://host:8786) or "
                        "local[:N] for N local worker processes (default: a process pool, --workers)")
    b.add_argument("--compress", action="store_true",
                   help="write the compressed tree (same first move, feasible and boundary flag "
                        "everywhere) to --out and keep the full tree as NAME-full.npz beside it")
    b.add_argument("--resume", action="store_true",
                   help="continue an interrupted build from its checkpoint (same config required)")
    b.add_argument("--checkpoint", default=None, help="checkpoint file (default: OUT with .ckpt.npz)")
    b.add_argument("--checkpoint-interval", type=non_negative_float, default=60.0, metavar="S",
                   help="seconds between checkpoints, written at wave boundaries (0: every wave)")
    b.add_argument("--wave-size", type=count, default=1024, metavar="BOXES",
                   help="open boxes processed together per wave")
    b.add_argument("--chunk-points", type=count, default=48, metavar="P",
                   help="points per solver task sent to a worker")
    b.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override a config value (TOML syntax), e.g. --set builder.max_depth=12 "
                        "or --set 'problem.box_hi=[0.005, 0.15, 950000.0, 0.012]'; changes the hashes "
                        "(repeatable)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument("--sign-key", default=None, metavar="SECRET_KEY",
                   help="sign the written tree(s) with this Ed25519 secret key (qempc-partition keygen)")
    b.set_defaults(func=cmd_build)


def _add_keygen(sub: argparse._SubParsersAction) -> None:
    k = sub.add_parser("keygen", help="write a new Ed25519 key pair for signing trees",
                       formatter_class=HelpFormatter,
                       description="Write a secret key (mode 0600, never overwritten) and its public key. "
                                   "Sign trees with the secret key (sign, build --sign-key); a runtime "
                                   "given the public key (qempc-runtime check/run --trusted-key) refuses "
                                   "a tree that is unsigned, signed by another key or altered. Needs "
                                   "PyNaCl (pip install 'qempc[signing]').")
    k.add_argument("--out", required=True, metavar="SECRET_KEY", help="secret key file to create")
    k.add_argument("--public", default=None, metavar="PUBLIC_KEY",
                   help="public key file (default: SECRET_KEY.pub)")
    k.set_defaults(func=cmd_keygen)


def _add_sign(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser("sign", help="sign a tree artifact with an Ed25519 secret key",
                       formatter_class=HelpFormatter,
                       description="Verify the tree (schema, checksum, structure), then store an Ed25519 "
                                   "signature over its checksum in the same .npz (the tree is unchanged; "
                                   "a new signature replaces an old one).")
    g.add_argument("tree", help="tree artifact (.npz)")
    g.add_argument("--key", required=True, metavar="SECRET_KEY", help="secret key file (qempc-partition keygen)")
    g.add_argument("--out", default=None, help="write the signed tree here (default: in place)")
    g.set_defaults(func=cmd_sign)


def _add_inspect(sub: argparse._SubParsersAction) -> None:
    i = sub.add_parser("inspect", help="summarise a tree artifact", formatter_class=HelpFormatter,
                       description="Regions (= leaves), worst-case comparisons (depth), feasible and "
                                   "infeasible regions, eps_0 histogram, file size, build time, settings.")
    i.add_argument("tree", help="tree artifact (.npz)")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")
    i.set_defaults(func=cmd_inspect)


def _add_validate(sub: argparse._SubParsersAction) -> None:
    v = sub.add_parser("validate", help="check a tree against the exact solver at random points",
                       formatter_class=HelpFormatter,
                       description="Sample X uniformly (seeded), solve P2 exactly at every sample and "
                                   "compare with the tree's constant sequence K_0: fraction feasible, "
                                   "fraction within eps(x) = max(eps_a, eps_r V*(x)), error quantiles "
                                   "and the worst points.")
    v.add_argument("tree", help="tree artifact (.npz)")
    v.add_argument("--samples", type=count, default=10000, help="number of random points")
    v.add_argument("--seed", type=seed, default=0, help="random seed")
    v.add_argument("--config", default=None,
                   help="TOML config of the problem (default: the definition stored in the tree); "
                        "the tree must match it")
    v.add_argument("--workers", type=count, default=None, help="worker processes (default: all cores)")
    v.add_argument("--worst", type=int_at_least(0), default=10,
                   help="number of worst points listed")
    v.add_argument("--json", action="store_true", help="print JSON instead of text")
    v.add_argument("--out", default=None, help="also write the JSON report to this file")
    v.set_defaults(func=cmd_validate)


def _add_compress(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("compress", help="merge sibling regions with the same first move, feasible and boundary flag",
                       formatter_class=HelpFormatter,
                       description="Collapse, bottom-up until nothing changes, every subtree whose regions "
                                   "all have the same first move u, feasible flag and boundary flag into one "
                                   "region. The runtime's command and mode are unchanged at every point; "
                                   "the depth does not grow; the problem and settings hashes stay. A "
                                   "merged region keeps the record (sequence K_0, eps, tolerance, status) "
                                   "of its part with the worst status, then the largest eps. The header's "
                                   "stats.compressed records the input's checksum.")
    c.add_argument("tree", help="tree artifact (.npz)")
    c.add_argument("--out", required=True, help="compressed artifact (.npz); not the input file")
    c.add_argument("--json", action="store_true", help="print the counts as JSON")
    c.set_defaults(func=cmd_compress)


def _add_plot(sub: argparse._SubParsersAction) -> None:
    pl = sub.add_parser("plot", help="plot a 2-D slice of the partition: first move or error J - V*",
                        formatter_class=HelpFormatter,
                        description="Fix all parameters but two and draw that slice. The axes are the "
                                    "tree's own parameters (its partition coordinates), labelled with "
                                    "their names and units as the problem defines them; m, m/s and Pa "
                                    "are drawn as mm, mm/s and bar, other units as stored (the tree "
                                    "stores SI). --show first-move: the regions with their "
                                    "edges, a colour per first move (VENT/HOLD/FILL for the clutch's "
                                    "valve levels, u=<value> otherwise), infeasible regions "
                                    "cross-hatched. --show error: seeded uniform samples of the slice, the "
                                    "exact problem solved at each, the error J - V* of the region's "
                                    "sequence coloured on a log scale, samples in infeasible regions marked.")
    pl.add_argument("tree", help="tree artifact (.npz)")
    pl.add_argument("--slice", default="", metavar="NAME=VALUE,...",
                    help='values of all but two parameters in SI units, e.g. "v=0,r=0.012" for the '
                         'clutch (omit for a 2-D tree)')
    pl.add_argument("--out", required=True, help="image file (.png, .svg, .pdf)")
    pl.add_argument("--show", choices=("first-move", "error"), default="first-move",
                    help="first-move: the partition's first move; error: J - V* at samples")
    pl.add_argument("--samples", type=count, default=2000,
                    help="--show error: samples of the slice")
    pl.add_argument("--seed", type=seed, default=0, help="--show error: random seed")
    pl.add_argument("--config", default=None,
                    help="--show error: TOML config of the problem (default: the definition stored in "
                         "the tree); the tree must match it")
    pl.add_argument("--workers", type=count, default=None,
                    help="--show error: solver threads (default: all cores)")
    pl.set_defaults(func=cmd_plot)


def _add_export_c(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser("export-c", help="export the tree as C99 source for an ECU", formatter_class=HelpFormatter,
                       description="Write PREFIX.h and PREFIX.c: const arrays and a lookup function "
                                   "with the same comparisons as the Python evaluator; the descent is "
                                   "bounded by the tree's depth and returns -2 for corrupt tables.")
    e.add_argument("tree", help="tree artifact (.npz)")
    e.add_argument("--out", required=True, help="output directory")
    e.add_argument("--prefix", default="qempc_tree", help="C identifier prefix")
    e.add_argument("--layout", choices=("standard", "compact"), default="standard",
                   help="standard: the artifact's arrays and whole leaf records; compact: split values "
                        "indexed per axis, one code and one jump per node in pre-order, first move and "
                        "status per leaf (same leaves, a fraction of the flash)")
    e.set_defaults(func=cmd_export_c)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    sm = sub.add_parser("simulate", help="closed-loop simulation without CAN: tree, exact NMPC or any controller",
                        formatter_class=HelpFormatter,
                        description="Run controllers in closed loop against the problem's model (the design "
                                    "model of its kernels, or --model plant: the problem's own plant model) "
                                    "over a reference profile, once per noise seed (seeds 0..N-1, Gaussian "
                                    "measurement noise on the model state). Every Ts the state is measured, "
                                    "x~ is built from it and r(t) (the problem's parameter_map, or by name), "
                                    "the controller's level is held for Ts. Writes DIR/record.csv (every "
                                    "sample of every run), DIR/metrics.json (per controller: the problem's "
                                    "closed-loop cost, constraint violations, input switches, ..., mean "
                                    "[min, max] over the seeds, and the cost ratio to exact) and "
                                    "DIR/simulation.png (output vs reference, input levels, states; first "
                                    "seed). Profiles: const:R, step:T0=R0,T1=R1,... (held from each time), "
                                    "ramp:T0=R0,T1=R1,... (straight lines), or a CSV file with columns t,r "
                                    "(straight lines; a repeated t is a step). Times in s, values SI. "
                                    "API: partition_tools.simulate.")
    sm.add_argument("--config", required=True, help="TOML file with [plant] and [problem]")
    sm.add_argument("--tree", default=None, help="tree artifact (.npz) of the problem: the explicit controller")
    sm.add_argument("--controller", action="append", default=[], metavar="NAME",
                    help="explicit, exact, a registered controller or module:Class (repeatable: compared on "
                         "the same seeds; default: explicit with --tree)")
    sm.add_argument("--profile", required=True, metavar="SPEC|CSV",
                    help='reference profile, e.g. "step:0=0.4,30=0.6" or "const:0.5" or ref.csv')
    sm.add_argument("--duration", type=positive_float, required=True, metavar="S",
                    help="simulated time [s] (round(duration / Ts) samples)")
    sm.add_argument("--s0", default=None, metavar="NAME=VALUE,...",
                    help="initial model state, every state named, SI (default: init of the centre of X)")
    sm.add_argument("--noise", default=None, metavar="NAME=STD,...",
                    help="measurement noise, standard deviation per model state (SI), e.g. h=0.005")
    sm.add_argument("--noise-seeds", type=count, default=1, metavar="N", help="noise seeds 0..N-1")
    sm.add_argument("--model", choices=("design", "plant"), default="design",
                    help="design: the problem's kernels; plant: the problem's plant_model")
    sm.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sm.set_defaults(func=cmd_simulate)


def build_parser() -> argparse.ArgumentParser:
    """The ``qempc-partition`` parser with its nine subcommands."""
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=HelpFormatter,
        description="Explicit approximate MPC partitions (paper Algorithm 1): build a k-d tree "
                    "artifact from a TOML config, inspect, validate it against the exact solver, "
                    "compress it, plot 2-D slices, export it as C, simulate it in closed loop and sign it.")
    add_verbosity(p)
    p.add_argument("--log-level", default=None, choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="logging level on stderr, instead of -v (INFO prints one line per wave of the build)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_build, _add_inspect, _add_validate, _add_compress, _add_plot, _add_export_c, _add_simulate,
                _add_keygen, _add_sign):
        add(sub)
    return verbosity_anywhere(p)


def _run(args: argparse.Namespace) -> int:
    status = args.func(args)
    sys.stdout.flush()  # a closed pipe fails here, inside run_command, not at interpreter exit
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``qempc-partition``; returns the exit status."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    if args.log_level:
        logging.getLogger().setLevel(args.log_level)
    return run_command(PROG, _run, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
