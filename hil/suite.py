"""A comparison over several reference profiles: :func:`hil.compare.run_compare` on each, one table.

A single profile says little about a controller: the closed loop of an on/off
actuator with stick-slip friction is sensitive to single decisions, and a
change that helps one profile often costs another. :func:`run_suite` runs the
same comparison (controllers, runtime rules, noise seeds) on every profile of a
list and summarises each controller against a reference controller (default
``exact``) over all of them.

Profiles (:func:`parse_profiles`): a comma-separated list of anything
``--profile`` accepts, where ``random:A-B`` stands for ``random:A`` ...
``random:B``; e.g. ``clutch-typical,steps,random:1-12``.

Output directory::

    DIR/<profile>/        the comparison of that profile (``random:3`` -> ``random-3``)
    DIR/suite.json        {"profiles": {profile: {controller: row}}, "summary": {controller: ...},
                           "reference": "exact", "seeds": [...]}
    DIR/suite.md          the same as Markdown tables

A row (:func:`suite_row`) holds the controller's mean closed-loop cost and cost
after start-up over the noise seeds, valve switches and constraint violations,
and, against the reference run on the same profile and seeds,
``cost_vs_reference`` (ratio of the means), ``after_startup_vs_reference`` and
``switches_vs_reference``. The summary (:func:`summarize`) has, per controller,
the geometric mean and the worst of those ratios over the profiles, how many
profiles are within 3 % of the reference and how many are below a third
controller (``versus``, default ``relay``) in cost.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from runtime.jsonsafe import write_json

from .compare import run_compare
from .errors import HilConfigError
from .profiles import resolve_profile

__all__ = ["parse_profiles", "profile_dir", "suite_row", "summarize", "run_suite", "write_suite_markdown",
           "WITHIN"]

#: the "within" margin of the summary: cost at most 3 % above the reference
WITHIN = 0.03

_RANGE = re.compile(r"^random:(\d+)-(\d+)$")


def parse_profiles(text: str) -> list[str]:
    """``"clutch-typical,random:1-3"`` -> ``["clutch-typical", "random:1", "random:2", "random:3"]``.

    :raises HilConfigError: for an empty entry or range, or a profile named twice.
    """
    out: list[str] = []
    for item in (s.strip() for s in str(text).split(",")):
        if not item:
            raise HilConfigError(f"profile list {text!r}: empty entry")
        m = _RANGE.match(item)
        if m:
            a, b = int(m.group(1)), int(m.group(2))
            if b < a:
                raise HilConfigError(f"profile list {text!r}: {item} is an empty range")
            out.extend(f"random:{k}" for k in range(a, b + 1))
        else:
            out.append(item)
    if len(set(out)) != len(out):
        raise HilConfigError(f"profile list {text!r} names a profile twice")
    return out


def profile_dir(profile: str) -> str:
    """The directory name of a profile: the file stem for a file, ``:`` -> ``-``."""
    p = Path(profile)
    name = p.stem if p.suffix else profile
    return re.sub(r"[^A-Za-z0-9_.-]", "-", name)


def _ratio(a: Any, b: Any) -> float | None:
    if a is None or b is None or not b:
        return None
    return float(a) / float(b)


def suite_row(metrics: Mapping[str, Any], reference: Mapping[str, Any] | None) -> dict[str, Any]:
    """One controller on one profile (its ``comparison.json`` entry) against the reference's entry."""
    row = {k: metrics.get(k) for k in ("closed_loop_cost", "closed_loop_cost_min", "closed_loop_cost_max",
                                       "closed_loop_cost_after_startup", "valve_switches",
                                       "constraint_violations")}
    ref = reference or {}
    row["cost_vs_reference"] = _ratio(metrics.get("closed_loop_cost"), ref.get("closed_loop_cost"))
    row["after_startup_vs_reference"] = _ratio(metrics.get("closed_loop_cost_after_startup"),
                                               ref.get("closed_loop_cost_after_startup"))
    row["switches_vs_reference"] = _ratio(metrics.get("valve_switches"), ref.get("valve_switches"))
    return row


def _geomean(values: Sequence[float]) -> float | None:
    vals = [v for v in values if v is not None and v > 0]
    return math.exp(sum(math.log(v) for v in vals) / len(vals)) if vals else None


def summarize(rows: Mapping[str, Mapping[str, Mapping[str, Any]]], versus: str | None = "relay"
              ) -> dict[str, dict[str, Any]]:
    """Per controller over the profiles: geometric mean and worst of the ratios, counts."""
    names = sorted({n for per in rows.values() for n in per})
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        own = {p: per[name] for p, per in rows.items() if name in per}
        s: dict[str, Any] = {"profiles": len(own)}
        for key in ("cost_vs_reference", "after_startup_vs_reference", "switches_vs_reference"):
            vals = [r[key] for r in own.values() if r.get(key) is not None]
            s[f"{key}_geomean"] = _geomean(vals)
            s[f"{key}_worst"] = max(vals) if vals else None
        ratios = [r["cost_vs_reference"] for r in own.values() if r.get("cost_vs_reference") is not None]
        s["within_3_percent"] = sum(1 for v in ratios if v <= 1.0 + WITHIN)
        s["constraint_violations"] = sum(int(r.get("constraint_violations") or 0) for r in own.values())
        if versus and versus != name:
            below = [p for p, r in own.items() if versus in rows[p]
                     and r["closed_loop_cost"] is not None and rows[p][versus]["closed_loop_cost"] is not None
                     and r["closed_loop_cost"] < rows[p][versus]["closed_loop_cost"]]
            s[f"below_{versus}"] = len(below)
        out[name] = s
    return out


def run_suite(profiles: Sequence[str], controllers: Sequence[str] = ("explicit", "exact", "relay"), *,
              out_dir: str | Path, reference: str = "exact", versus: str | None = "relay",
              **compare: Any) -> dict[str, Any]:
    """:func:`hil.compare.run_compare` on every profile (same ``compare`` keyword arguments), then the
    rows against ``reference`` and the summary; writes ``suite.json`` and ``suite.md``. Returns the
    ``suite.json`` dictionary. ``reference`` and ``versus`` (None: no such count) must be among the
    controllers, and every profile must resolve, before anything runs (``HilConfigError``).

    :raises HilConfigError: for no profiles, ``reference``/``versus`` not among the controllers,
        two profiles sharing a directory, or a profile that does not resolve (``ProfileError``).
    :raises RuntimeConfigError: if the problem or runtime config is invalid.
    :raises ArtifactError: if a tree cannot be read or does not match the problem.
    :raises HilError: if a run fails (:func:`hil.run.run_hil`).
    :raises KeyboardInterrupt: if SIGINT/SIGTERM stopped a run.
    """
    if not profiles:
        raise HilConfigError("suite: no profiles")
    controllers = [c.strip() for c in controllers]
    for role, name in (("reference", reference), ("versus", versus)):
        if name is not None and name not in controllers:
            raise HilConfigError(f"suite: the {role} controller {name!r} is not among the controllers "
                              f"{','.join(controllers)}")
    for p in profiles:   # every profile is checked before the first run
        resolve_profile(p)
    out = Path(out_dir)
    dirs = [profile_dir(p) for p in profiles]
    if len(set(dirs)) != len(dirs):
        raise HilConfigError(f"suite: two profiles would share a directory: {dirs}")
    rows: dict[str, dict[str, Any]] = {}
    seeds = None
    for prof, d in zip(profiles, dirs):
        comp = run_compare(prof, controllers, out_dir=out / d, **compare)
        ref = comp.get(reference)
        rows[prof] = {n: suite_row(m, ref) for n, m in comp.items()}
        seeds = seeds or next(iter(comp.values())).get("seeds")
    result = {"reference": reference, "versus": versus, "seeds": seeds, "controllers": controllers,
              "profiles": rows, "summary": summarize(rows, versus)}
    write_json(out / "suite.json", result)
    write_suite_markdown(result, out / "suite.md")
    return result


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else fmt.format(v)


def write_suite_markdown(result: Mapping[str, Any], path: str | Path) -> Path:
    """``suite.md``: one row per profile and controller, then the summary per controller."""
    ref = result.get("reference") or "-"
    lines = [f"# Comparison over {len(result['profiles'])} profiles",
             "", f"Mean over the plant noise seeds {result.get('seeds')}; ratios against `{ref}`.", "",
             "| profile | controller | closed-loop cost | vs ref | after start-up vs ref | switches vs ref "
             "| violations |", "|---|---|---|---|---|---|---|"]
    for prof, per in result["profiles"].items():
        for name, r in per.items():
            lines.append(f"| {prof} | {name} | {_f(r['closed_loop_cost'], '{:.4g}')} "
                         f"| {_f(r['cost_vs_reference'], '{:.3f}')} | {_f(r['after_startup_vs_reference'], '{:.3f}')} "
                         f"| {_f(r['switches_vs_reference'], '{:.2f}')} | {r.get('constraint_violations')} |")
    versus = result.get("versus")
    lines += ["", "| controller | profiles | cost vs ref: geomean / worst | after start-up: geomean / worst "
              "| switches: geomean / worst | within 3 % | " + (f"below {versus} |" if versus else "|")
              + " violations |", "|---|---|---|---|---|---|---|---|"]
    for name, s in result["summary"].items():
        below = s.get(f"below_{versus}") if versus else None
        lines.append(f"| {name} | {s['profiles']} | {_f(s['cost_vs_reference_geomean'], '{:.3f}')} / "
                     f"{_f(s['cost_vs_reference_worst'], '{:.3f}')} | "
                     f"{_f(s['after_startup_vs_reference_geomean'], '{:.3f}')} / "
                     f"{_f(s['after_startup_vs_reference_worst'], '{:.3f}')} | "
                     f"{_f(s['switches_vs_reference_geomean'], '{:.2f}')} / "
                     f"{_f(s['switches_vs_reference_worst'], '{:.2f}')} | {s['within_3_percent']} | "
                     f"{'-' if below is None else below} | {s['constraint_violations']} |")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p
