"""Reference profiles r(t) for the TCU reference player of the test bench.

A profile is a list of breakpoints ``(t, r)`` joined by straight lines, with
explicit *step markers*: a breakpoint marked ``step`` holds the previous value
up to its time and jumps there (r is right-continuous). Before the first
breakpoint r is the first value, after the last one the last value.

Built-in profiles (:data:`BUILTIN`), all in metres:

``clutch-typical`` (3.0 s): engaged at 1 mm; disengage to 20 mm in 0.2 s
    (0.3-0.5 s); hold; return to the touch point 12 mm (1.2-1.4 s); hold;
    slow ramp down to 2 mm (1.7-2.7 s); hold.
``steps`` (4.0 s): steps every 0.5 s across the range
    2 -> 8 -> 15 -> 22 -> 10 -> 4 -> 18 -> 1 mm.
``random`` (:func:`random_profile`, ``--profile random --seed N`` or
    ``random:N``): seeded steps and ramps over the whole reference range.

Files (``--profile FILE``):

TOML::

    name = "my-profile"          # optional (default: file stem)
    duration = 3.0               # optional (default: last breakpoint time)
    points = [[0.0, 0.001], [0.3, 0.001], [0.5, 0.020], [1.0, 0.012, "step"]]
    # or, equivalently, [[point]] tables: t = 1.0, r = 0.012, step = true

CSV (header row required; columns ``t``/``time``, ``r``/``reference`` and
optionally ``kind`` with ``step`` or ``ramp``/empty; ``#`` starts a comment)::

    t,r,kind
    0.0,0.001,
    0.5,0.020,step
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np

from qempc.tomlconf import read_text, read_toml

from .errors import ProfileError

__all__ = ["ReferenceProfile", "BUILTIN", "load_profile", "builtin_profile", "random_profile",
           "resolve_profile"]

#: Values the ClutchReference frame can carry [m] (DBC range of Reference).
R_RANGE = (-0.01, 0.05)


@dataclass(frozen=True)
class ReferenceProfile:
    """Piecewise-linear reference with steps; ``times``/``values`` include both
    sides of every step (equal times), ``steps`` are the step times."""

    name: str
    times: tuple[float, ...]
    values: tuple[float, ...]
    duration: float
    steps: tuple[float, ...] = ()

    @classmethod
    def from_breakpoints(cls, name: str, points: Iterable[Sequence], duration: float | None = None,
                         source: str = "<profile>") -> "ReferenceProfile":
        """From ``(t, r)`` or ``(t, r, "step"|"ramp"|bool)`` breakpoints.

        >>> p = ReferenceProfile.from_breakpoints("demo", [(0.0, 0.001), (1.0, 0.003), (2.0, 0.010, "step")])
        >>> p.value(0.5), p.value(1.999), p.value(2.0), p.duration
        (0.002, 0.003, 0.01, 2.0)

        :raises hil.errors.ProfileError: a malformed point, time going back, a reference
            outside the ClutchReference range, no points or a bad duration
        """
        times: list[float] = []
        values: list[float] = []
        steps: list[float] = []
        for i, p in enumerate(points):
            if not isinstance(p, (list, tuple)) or len(p) not in (2, 3):
                raise ProfileError(f"{source}: point {i}: expected [t, r] or [t, r, \"step\"], got {p!r}")
            t, r = _number(p[0], f"{source}: point {i} t"), _number(p[1], f"{source}: point {i} r")
            kind = p[2] if len(p) == 3 else "ramp"
            is_step = _kind(kind, f"{source}: point {i}")
            if t < 0.0:
                raise ProfileError(f"{source}: point {i}: time {t} s is negative")
            if times and t < times[-1]:
                raise ProfileError(f"{source}: point {i}: time {t} s goes back (previous {times[-1]} s)")
            if not R_RANGE[0] <= r <= R_RANGE[1]:
                raise ProfileError(f"{source}: point {i}: reference {r} m outside the ClutchReference "
                                   f"range [{R_RANGE[0]}, {R_RANGE[1]}] m (units are metres)")
            if is_step and times:
                times.append(t)
                values.append(values[-1])
                steps.append(t)
            times.append(t)
            values.append(r)
        if not times:
            raise ProfileError(f"{source}: profile has no points")
        if duration is None:
            duration = times[-1]
        duration = _number(duration, f"{source}: duration")
        if duration <= 0.0:
            raise ProfileError(f"{source}: duration must be > 0 s, got {duration}")
        if duration < times[-1]:
            raise ProfileError(f"{source}: duration {duration} s ends before the last point ({times[-1]} s)")
        return cls(name, tuple(times), tuple(values), float(duration), tuple(steps))

    def value(self, t: float) -> float:
        """r(t) [m] (right-continuous at steps; the first value before the start, the last after the end).

        >>> round(BUILTIN["clutch-typical"].value(0.4), 6)    # half-way up the 0.3-0.5 s ramp, 1 -> 20 mm
        0.0105
        """
        ts, vs = self.times, self.values
        if t < ts[0]:
            return vs[0]
        j = int(np.searchsorted(ts, t, side="right")) - 1
        if j >= len(ts) - 1:
            return vs[-1]
        t0, t1 = ts[j], ts[j + 1]
        if t1 <= t0:
            return vs[j + 1]
        return vs[j] + (vs[j + 1] - vs[j]) * (t - t0) / (t1 - t0)

    __call__ = value

    def ahead(self, t: float, horizon: float) -> float:
        """r(t + horizon) [m], the reference ``horizon`` s ahead (the last value beyond the end).

        >>> p = BUILTIN["steps"]
        >>> p.ahead(0.4, 0.1), p.ahead(3.99, 0.1) == p.values[-1]
        (0.008, True)
        """
        return self.value(t + horizon)

    def sample(self, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, r) on the grid 0, ts, ..., duration."""
        n = int(round(self.duration / ts))
        t = np.arange(n + 1) * ts
        return t, np.array([self.value(float(x)) for x in t])

    def as_dict(self) -> dict:
        """The profile as plain JSON values."""
        return {"name": self.name, "duration": self.duration, "times": list(self.times),
                "values": list(self.values), "steps": list(self.steps)}


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProfileError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _kind(kind, where: str) -> bool:
    if isinstance(kind, bool):
        return kind
    if isinstance(kind, str) and kind.strip().lower() in ("step", "s"):
        return True
    if isinstance(kind, str) and kind.strip().lower() in ("", "ramp", "linear", "r"):
        return False
    raise ProfileError(f"{where}: marker must be 'step' or 'ramp', got {kind!r}")


MM = 1e-3

#: Built-in profiles by name.
BUILTIN: dict[str, ReferenceProfile] = {
    "clutch-typical": ReferenceProfile.from_breakpoints("clutch-typical", [
        (0.0, 1.0 * MM), (0.3, 1.0 * MM), (0.5, 20.0 * MM), (1.2, 20.0 * MM), (1.4, 12.0 * MM),
        (1.7, 12.0 * MM), (2.7, 2.0 * MM), (3.0, 2.0 * MM)], duration=3.0, source="clutch-typical"),
    "steps": ReferenceProfile.from_breakpoints("steps", [
        (0.0, 2.0 * MM), (0.5, 8.0 * MM, "step"), (1.0, 15.0 * MM, "step"), (1.5, 22.0 * MM, "step"),
        (2.0, 10.0 * MM, "step"), (2.5, 4.0 * MM, "step"), (3.0, 18.0 * MM, "step"),
        (3.5, 1.0 * MM, "step")], duration=4.0, source="steps"),
}


def builtin_profile(name: str) -> ReferenceProfile:
    """A built-in profile by name.

    >>> builtin_profile("steps").duration
    4.0

    :raises hil.errors.ProfileError: an unknown name (the message lists the built-in ones)
    """
    try:
        return BUILTIN[name]
    except KeyError as exc:
        raise ProfileError(f"unknown profile {name!r}; built-in: {', '.join(sorted(BUILTIN))} "
                           "(or give a .toml/.csv file)") from exc


def _load_toml(path: Path) -> ReferenceProfile:
    data = read_toml(path, "profile", error=ProfileError)
    unknown = sorted(set(data) - {"name", "duration", "points", "point", "description"})
    if unknown:
        raise ProfileError(f"{path}: unknown key(s): {', '.join(unknown)}")
    if "points" in data and "point" in data:
        raise ProfileError(f"{path}: give either points = [...] or [[point]] tables, not both")
    if "point" in data:
        raw = data["point"]
        if not isinstance(raw, list):
            raise ProfileError(f"{path}: [[point]] must be an array of tables")
        points = []
        for i, p in enumerate(raw):
            if not isinstance(p, dict) or "t" not in p or "r" not in p:
                raise ProfileError(f"{path}: [[point]] {i}: needs t and r")
            extra = sorted(set(p) - {"t", "r", "step"})
            if extra:
                raise ProfileError(f"{path}: [[point]] {i}: unknown key(s) {', '.join(extra)}")
            points.append((p["t"], p["r"], bool(p.get("step", False))))
    else:
        points = data.get("points")
        if not isinstance(points, list):
            raise ProfileError(f"{path}: needs points = [[t, r], ...] or [[point]] tables")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise ProfileError(f"{path}: name must be a string")
    return ReferenceProfile.from_breakpoints(name, points, data.get("duration"), str(path))


def _load_csv(path: Path) -> ReferenceProfile:
    text = read_text(path, "profile", ProfileError)
    try:
        rows = list(csv.reader(ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")))
    except csv.Error as exc:        # a NUL byte, a field over the csv module's limit
        raise ProfileError(f"{path}: not a CSV profile: {exc}") from exc
    if not rows:
        raise ProfileError(f"{path}: empty CSV")
    header = [h.strip().lower() for h in rows[0]]
    try:
        it = header.index("t") if "t" in header else header.index("time")
        ir = header.index("r") if "r" in header else header.index("reference")
    except ValueError as exc:
        raise ProfileError(f"{path}: header must name the columns t (or time) and r (or reference), "
                           f"got {rows[0]}") from exc
    ik = header.index("kind") if "kind" in header else (header.index("step") if "step" in header else None)
    points = []
    for line, row in enumerate(rows[1:], start=2):
        try:
            t = float(row[it])
            r = float(row[ir])
        except (ValueError, IndexError) as exc:
            raise ProfileError(f"{path}: line {line}: expected numbers in columns t and r, got {row}") from exc
        kind = row[ik].strip() if ik is not None and ik < len(row) else ""
        if kind.lower() in ("1", "true", "yes"):
            kind = "step"
        elif kind.lower() in ("0", "false", "no"):
            kind = ""
        points.append((t, r, kind))
    return ReferenceProfile.from_breakpoints(path.stem, points, None, f"{path}")


def load_profile(spec: str | Path) -> ReferenceProfile:
    """A built-in profile by name, or a ``.toml`` / ``.csv`` file (module docstring).

    :raises hil.errors.ProfileError: an unknown name, a missing or unreadable file, a file
        larger than :data:`qempc.tomlconf.MAX_TEXT_BYTES` or not UTF-8 text
        (:func:`qempc.tomlconf.read_text`), or a file that is not a valid profile
    """
    s = str(spec)
    if s in BUILTIN:
        return BUILTIN[s]
    path = Path(s)
    if path.suffix.lower() in (".toml", ".csv"):
        if not path.is_file():
            raise ProfileError(f"{path}: profile file not found")
        try:
            return _load_toml(path) if path.suffix.lower() == ".toml" else _load_csv(path)
        except OSError as exc:
            raise ProfileError(f"{path}: cannot read profile: {exc}") from exc
    return builtin_profile(s)


def random_profile(seed: int, *, duration: float = 4.0, r_min: float = 0.001, r_max: float = 0.023,
                   min_change: float = 0.002, hold: tuple[float, float] = (0.25, 0.6),
                   ramp: tuple[float, float] = (0.1, 0.5), p_step: float = 0.5) -> ReferenceProfile:
    """A seeded random sequence of reference steps and ramps over [r_min, r_max] [m].

    Starts at ``r_min`` (the engaged clutch, like ``clutch-typical``: the plant
    starts at rest at y = 0 with ambient pressure, and a first reference more
    than e_sat away makes P2 infeasible at the saturated error (30), so the
    runtime would HOLD there for ever); then repeatedly holds for U(hold) s and
    moves to a new random level at least ``min_change`` away, by a step
    (probability ``p_step``) or a ramp of U(ramp) s, until ``duration``.
    Same seed, same profile.

    >>> random_profile(3).times == random_profile(3).times, random_profile(3).name
    (True, 'random-3')

    :raises hil.errors.ProfileError: a seed that is not an integer >= 0, or a bad range
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ProfileError(f"random profile: seed must be an integer >= 0, got {seed!r}")
    if not (0.0 < r_min < r_max) or not min_change < (r_max - r_min):
        raise ProfileError(f"random profile: bad range r_min={r_min}, r_max={r_max}, min_change={min_change}")
    rng = np.random.default_rng(int(seed))
    level = float(r_min)
    points: list[tuple] = [(0.0, level)]
    t = 0.0
    while True:
        t += float(rng.uniform(*hold))
        if t >= duration:
            break
        while True:
            new = float(rng.uniform(r_min, r_max))
            if abs(new - level) >= min_change:
                break
        if rng.random() < p_step:
            points.append((round(t, 4), new, "step"))
        else:
            points.append((round(t, 4), level))
            t += float(rng.uniform(*ramp))
            if t >= duration:
                t = duration
            points.append((round(t, 4), new))
        level = new
    return ReferenceProfile.from_breakpoints(f"random-{int(seed)}", points, duration=duration,
                                             source=f"random --seed {seed}")


def resolve_profile(spec: str | ReferenceProfile, seed: Optional[int] = None,
                    duration: Optional[float] = None) -> ReferenceProfile:
    """A profile from a built-in name, a file, ``random`` (with ``seed``) or ``random:N``.

    >>> resolve_profile("random:7") == random_profile(7), resolve_profile("steps").name
    (True, 'steps')

    :raises hil.errors.ProfileError: as :func:`load_profile` and :func:`random_profile`,
        or ``random:`` without an integer seed
    """
    if isinstance(spec, ReferenceProfile):
        return spec
    s = str(spec)
    if s == "random" or s.startswith("random:"):
        if s.startswith("random:"):
            try:
                seed = int(s.split(":", 1)[1])
            except ValueError as exc:
                raise ProfileError(f"profile {s!r}: expected random:SEED with an integer seed") from exc
        kw = {} if duration is None else {"duration": float(duration)}
        return random_profile(1 if seed is None else int(seed), **kw)
    return load_profile(s)
