"""The clutch's state estimation in C (ecu/qempc_est.c, ecu/qempc_pred.c) against the Python runtime, bit for bit.

The C is built with gcc into a shared library (ctypes) with the constants that
``ecu/qempc_gen_state.py`` generates from configs/clutch.toml and configs/runtime.toml. Every compared
value must be the same IEEE double (same bits; no tolerance):

* ``VelocityEstimator`` (both ``[estimator] model``s) against ``qempc_est_*``: v, y, disturbance,
  innovation, valid, resets and ``extrapolate`` after every call, on seeded random input
  sequences with lost frames (steps 1..4), innovation resets, end stops, invalidation and coasting;
* the delay compensation (``runtime.predictor.create_compensation``: ``ClutchPredictor``, numba-compiled
  as in the runtime) against ``qempc_pred_predict``, both schemes, and ``simplified_step`` /
  ``ros4_step`` with random durations and sub-step counts;
* slow: recorded closed-loop runs (``qempc-hil run --clock lockstep``: clutch-typical, steps,
  random:1 and one with sensor drop-outs) replayed through both.
"""
from __future__ import annotations

import copy
import csv
import ctypes
import dataclasses
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from support import ROOT

sys.path.insert(0, str(ROOT / "ecu"))
import qempc_gen_state  # noqa: E402

from runtime.config import load_problem_config, load_runtime_config  # noqa: E402
from runtime.estimator import VelocityEstimator  # noqa: E402
from runtime.predictor import create_compensation  # noqa: E402

PROBLEM = ROOT / "configs" / "clutch.toml"
RUNTIME = ROOT / "configs" / "runtime.toml"
MODELS = ("pressure", "kinematic")
SCHEMES = ("rk4", "ros4")


class _PState(ctypes.Structure):
    _fields_ = [("y", ctypes.c_double), ("v", ctypes.c_double), ("p_a", ctypes.c_double)]


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


class Compare:
    """Counts compared values and collects the differences (bit patterns)."""

    def __init__(self) -> None:
        self.n = 0
        self.diffs: list = []

    def eq(self, what, py, c) -> None:
        self.n += 1
        if isinstance(py, float) or isinstance(c, float):
            same = _bits(float(py)) == _bits(float(c)) or (math.isnan(py) and math.isnan(c))
        else:
            same = py == c
        if not same and len(self.diffs) < 20:
            self.diffs.append((what, py, c))
        elif not same:
            self.diffs.append(None)

    def check(self) -> None:
        assert not self.diffs, f"{len(self.diffs)} of {self.n} values differ, e.g. {self.diffs[:5]}"


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("c_state")
    so = ctypes.CDLL(str(qempc_gen_state.build_shared(out)))
    d, i, p = ctypes.c_double, ctypes.c_int, ctypes.c_void_p
    pd = ctypes.POINTER(ctypes.c_double)
    ps = ctypes.POINTER(_PState)
    sigs = {
        "qempc_est_init": (None, [p, p]), "qempc_est_update": (d, [p, d, d, d, i]),
        "qempc_est_extrapolate": (None, [p, i, pd, pd]), "qempc_est_invalidate": (None, [p]),
        "qempc_est_position": (d, [p]), "qempc_est_velocity": (d, [p]), "qempc_est_disturbance": (d, [p]),
        "qempc_est_innovation": (d, [p]), "qempc_est_valid": (i, [p]), "qempc_est_resets": (ctypes.c_uint32, [p]),
        "qempc_est_size": (ctypes.c_size_t, []), "qempc_pred_size": (ctypes.c_size_t, []),
        "qempc_pred_init": (i, [p, p, i]), "qempc_pred_predict": (None, [p, d, d, d, i, ps]),
        "qempc_simplified_step": (None, [p, d, d, d, i, d, i, ps]),
        "qempc_ros4_step": (None, [p, d, d, d, i, d, i, i, ps]),
    }
    for name, (res, args) in sigs.items():
        f = getattr(so, name)
        f.restype, f.argtypes = res, args
    return so


def _params(lib, model: str):
    return ctypes.addressof(ctypes.c_char.in_dll(lib, f"qempc_state_params_{model}"))


@pytest.fixture(scope="module")
def configs():
    problem = load_problem_config(PROBLEM)
    return problem, load_runtime_config(RUNTIME)


_PROTO: dict = {}


def _py_estimator(configs, model):
    """A fresh VelocityEstimator of the configs with ``[estimator] model`` (a copy of one built once)."""
    problem, cfg = configs
    key = (id(configs), model)
    if key not in _PROTO:
        _PROTO[key] = VelocityEstimator(dataclasses.replace(cfg.estimator, model=model), problem)
    return copy.copy(_PROTO[key])


def _py_compensation(configs, scheme):
    problem, cfg = configs
    refine = cfg.predictor.refine if scheme == "ros4" else None
    return create_compensation(dataclasses.replace(cfg.predictor, name="clutch", scheme=scheme, refine=refine),
                               problem)


class CEstimator:
    def __init__(self, lib, model: str) -> None:
        self.lib = lib
        self.buf = ctypes.create_string_buffer(lib.qempc_est_size())
        self.ptr = ctypes.addressof(self.buf)
        lib.qempc_est_init(self.ptr, _params(lib, model))

    def update(self, y, p_a, p_b, steps):
        return self.lib.qempc_est_update(self.ptr, y, p_a, p_b, steps)

    def invalidate(self):
        self.lib.qempc_est_invalidate(self.ptr)

    def extrapolate(self, steps):
        y, v = ctypes.c_double(), ctypes.c_double()
        self.lib.qempc_est_extrapolate(self.ptr, steps, ctypes.byref(y), ctypes.byref(v))
        return y.value, v.value

    def state(self):
        L, p = self.lib, self.ptr
        return (L.qempc_est_position(p), L.qempc_est_velocity(p), L.qempc_est_disturbance(p),
                L.qempc_est_innovation(p), bool(L.qempc_est_valid(p)), int(L.qempc_est_resets(p)))


class CPredictor:
    def __init__(self, lib, scheme: str, model: str = "pressure") -> None:
        self.lib = lib
        self.buf = ctypes.create_string_buffer(lib.qempc_pred_size())
        self.ptr = ctypes.addressof(self.buf)
        assert lib.qempc_pred_init(self.ptr, _params(lib, model), SCHEMES.index(scheme)) == 0
        self.out = _PState()

    def predict(self, y, v, p_a, u):
        self.lib.qempc_pred_predict(self.ptr, y, v, p_a, u, ctypes.byref(self.out))
        return self.out.y, self.out.v, self.out.p_a


def _py_state(est):
    return (est.position, est.velocity, est.disturbance, est.innovation, est.valid, est.resets)


def _compare_est(cmp, tag, py, c):
    for name, a, b in zip(("y", "v", "d", "innovation", "valid", "resets"), _py_state(py), c.state()):
        cmp.eq((tag, name), a, b)


# ---------------------------------------------------------------- random inputs (fast)
def _random_sequence(rng, n):
    """(op, args) of a seeded estimator session: a moving piston with noise, jumps, stops, drop-outs."""
    ops = []
    y, v = rng.uniform(0.0, 0.03), 0.0
    for _ in range(n):
        r = rng.random()
        if r < 0.03:
            ops.append(("invalidate", ()))
            continue
        if r < 0.08:
            ops.append(("extrapolate", (int(rng.integers(0, 5)),)))
            continue
        if r < 0.12:  # a jump larger than the reset innovation (2 mm)
            y = float(np.clip(y + rng.choice([-1, 1]) * rng.uniform(0.0021, 0.01), -0.001, 0.031))
        v = float(np.clip(v + rng.normal(0.0, 0.01), -0.3, 0.3))
        y = y + 0.01 * v
        if y < 0.0 or y > 0.03:  # the piston rests on an end stop until it turns
            y = min(max(y, 0.0), 0.03)
            if rng.random() < 0.1:
                v = -0.5 * v
        y_meas = y + float(rng.normal(0.0, 5e-6))
        p_b = float(rng.uniform(1.0e5, 1.04e5))
        hold = 101300.0 + (4000.0 * (1.0 - math.exp(-500.0 * y_meas)) - 20000.0 * y_meas) / 0.0123
        r = rng.random()
        if r < 0.1:  # anywhere from ambient to supply: large forces, innovation resets
            p_a = float(rng.uniform(0.9e5, 9.6e5))
        elif r < 0.4:  # the net force about the Coulomb friction: Karnopp stick band
            p_a = hold + float(rng.normal(0.0, 2e4))
        else:
            p_a = hold + float(rng.normal(0.0, 2e3))
        steps = int(rng.choice([1, 1, 1, 1, 2, 3, 4, 0]))
        ops.append(("update", (y_meas, p_a, p_b, steps)))
    return ops


def _run_sequence(cmp, py, c, ops, tag):
    for k, (op, args) in enumerate(ops):
        if op == "invalidate":
            py.invalidate()
            c.invalidate()
        elif op == "extrapolate":
            for a, b in zip(py.extrapolate(*args), c.extrapolate(*args)):
                cmp.eq((tag, k, "extrapolate"), a, b)
        else:
            cmp.eq((tag, k, "update"), py.update(*args), c.update(*args))
        _compare_est(cmp, (tag, k), py, c)


@pytest.mark.parametrize("model", MODELS)
def test_estimator_random_sequences_bit_exact(lib, configs, model):
    cmp = Compare()
    resets = stops = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        py, c = _py_estimator(configs, model), CEstimator(lib, model)
        ops = _random_sequence(rng, 400)
        _run_sequence(cmp, py, c, ops, (model, seed))
        resets += py.resets
        stops += sum(1 for op, a in ops if op == "update" and (a[0] <= 1.5e-5 or a[0] >= 0.03 - 1.5e-5))
    cmp.check()
    assert (cmp.n, resets > 50, stops > 300) == (cmp.n, True, True) and cmp.n > 30_000, (resets, stops)
    print(f"{model}: {cmp.n} values, {resets} resets, {stops} updates at a stop, 0 differences")


@pytest.mark.slow
def test_estimator_hypothesis(lib, configs):
    hyp = pytest.importorskip("hypothesis")
    st = hyp.strategies
    finite = dict(allow_nan=False, allow_infinity=False)
    update = st.tuples(st.just("update"), st.tuples(st.floats(-0.002, 0.032, **finite), st.floats(5e4, 1e6, **finite),
                                                    st.floats(5e4, 2e5, **finite), st.integers(-1, 4)))
    other = st.one_of(st.tuples(st.just("invalidate"), st.just(())),
                      st.tuples(st.just("extrapolate"), st.tuples(st.integers(0, 6))))
    cmp = Compare()

    @hyp.settings(max_examples=300, deadline=None, derandomize=True, database=None)
    @hyp.given(st.sampled_from(MODELS), st.lists(st.one_of(update, update, update, other), min_size=1, max_size=40))
    def run(model, ops):
        _run_sequence(cmp, _py_estimator(configs, model), CEstimator(lib, model), ops, model)

    run()
    cmp.check()
    assert cmp.n > 10_000
    print(f"hypothesis: {cmp.n} values, 0 differences")


def _random_states(rng, n):
    y = rng.uniform(-0.001, 0.031, n)
    v = np.where(rng.random(n) < 0.5, rng.normal(0.0, 0.01, n), rng.uniform(-0.3, 0.3, n))
    p = rng.uniform(0.8e5, 9.8e5, n)
    near = rng.random(n) < 0.2  # pressure ratios in the laminar band and at the supply/ambient
    p[near] = rng.choice([101300.0, 950000.0], int(near.sum())) * (1.0 + rng.normal(0.0, 3e-3, int(near.sum())))
    u = rng.choice([1, 2, 3, 3, 1, 0], n)
    return y, v, p, u


@pytest.mark.parametrize("scheme", SCHEMES)
def test_predictor_random_states_bit_exact(lib, configs, scheme):
    comp = _py_compensation(configs, scheme)
    cp = CPredictor(lib, scheme)
    y, v, p, u = _random_states(np.random.default_rng(1), 1500)
    cmp = Compare()
    for k in range(len(y)):
        a = comp.predict(float(y[k]), float(v[k]), float(p[k]), int(u[k]))
        b = cp.predict(float(y[k]), float(v[k]), float(p[k]), int(u[k]))
        for name, x1, x2 in zip("yvp", a, b):
            cmp.eq((k, name), x1, x2)
    cmp.check()
    assert cmp.n == 4500


def test_reference_is_numba_compiled_as_in_the_runtime():
    """The Python reference of the predictor runs compiled, as the runtime runs it (when numba is installed)."""
    from plant_emulator import _jit
    from plant_emulator.physics import simplified_step
    from plant_emulator.predictor import ros4_step

    if not _jit.HAVE_NUMBA:
        pytest.skip("numba not installed: the reference runs as plain Python")
    assert type(simplified_step).__name__ == "CPUDispatcher" and type(ros4_step).__name__ == "CPUDispatcher"


def test_design_model_steps_bit_exact(lib, configs):
    """simplified_step and ros4_step with random durations, sub-step and refinement counts."""
    from plant_emulator.physics import simplified_step
    from plant_emulator.predictor import ros4_step

    prm = _py_compensation(configs, "rk4").predictor._prm
    cprm = _params(lib, "pressure")
    rng = np.random.default_rng(2)
    y, v, p, u = _random_states(rng, 600)
    out = _PState()
    cmp = Compare()
    for k in range(len(y)):
        args = (float(y[k]), float(v[k]), float(p[k]), int(u[k]))
        dur = float(rng.uniform(1e-4, 0.012))
        n_sub, n_ref = int(rng.integers(1, 25)), int(rng.integers(0, 4))
        lib.qempc_simplified_step(cprm, *args, dur, n_sub, ctypes.byref(out))
        for name, a, b in zip("yvp", simplified_step(*args, dur, n_sub, prm), (out.y, out.v, out.p_a)):
            cmp.eq(("rk4", k, name), a, b)
        n_sub = int(rng.integers(1, 5))
        lib.qempc_ros4_step(cprm, *args, dur, n_sub, n_ref, ctypes.byref(out))
        for name, a, b in zip("yvp", ros4_step(*args, dur, n_sub, prm, n_ref), (out.y, out.v, out.p_a)):
            cmp.eq(("ros4", k, name), a, b)
    cmp.check()
    assert cmp.n == 3600


# ---------------------------------------------------------------- recorded closed-loop runs (slow)
RUNS = {
    "clutch-typical": ["--profile", "clutch-typical"],
    "steps": ["--profile", "steps"],
    "random-1": ["--profile", "random:1"],
    "drop-outs": ["--profile", "clutch-typical", "--fault", "drop:ClutchPosition:1.0:1.08",
                  "--fault", "drop:ClutchPosition:1.5:1.8"],
}


def _f(row, key):
    return float(row[key])


def replay(cycles: Path, lib, configs, model: str = "pressure"):
    """Replay a cycles.csv through the Python estimator and predictors and the C; returns
    (Compare, record_matches): the second counts cycles whose recorded v / predicted state the Python
    replay reproduced (a check that the replay is the loop's)."""
    problem, cfg = configs
    rows = list(csv.DictReader(cycles.open()))
    py, c = _py_estimator(configs, model), CEstimator(lib, model)
    comps = {s: _py_compensation(configs, s) for s in SCHEMES}
    cps = {s: CPredictor(lib, s, model) for s in SCHEMES}
    configured = cfg.predictor.scheme or "rk4"
    u_in_flight = cfg.failsafe_valve
    cmp, matches = Compare(), {"v": 0, "pred": 0, "updates": 0}
    for k, row in enumerate(rows):
        y = _f(row, "y")
        if row["trigger"] == "1" and not math.isnan(y):
            steps = 1 + int(row["lost"])
            a, b = py.update(y, _f(row, "p_A"), _f(row, "p_B"), steps), c.update(y, _f(row, "p_A"), _f(row, "p_B"), steps)
            cmp.eq((k, "v"), a, b)
            _compare_est(cmp, k, py, c)
            matches["updates"] += 1
            matches["v"] += _bits(a) == _bits(_f(row, "v"))
            for s in SCHEMES:
                pa = comps[s].predict(y, a, _f(row, "p_A"), u_in_flight)
                pc = cps[s].predict(y, b, _f(row, "p_A"), u_in_flight)
                for name, x1, x2 in zip("yvp", pa, pc):
                    cmp.eq((k, s, name), x1, x2)
                if s == configured and model == "pressure" and not math.isnan(_f(row, "y_pred")):
                    matches["pred"] += all(_bits(x) == _bits(_f(row, col))
                                           for x, col in zip(pa, ("y_pred", "v_pred", "p_A_pred")))
        elif math.isnan(y):  # no usable state: the loop's failsafe drops the estimate
            py.invalidate()
            c.invalidate()
        u_in_flight = int(row["u"])
    return cmp, matches


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("c_state_runs")
    paths = {}
    for name, args in RUNS.items():
        d = out / name
        subprocess.run([sys.executable, "-m", "hil", "run", "--tree", str(ROOT / "trees" / "clutch.npz"),
                        "--clock", "lockstep", "--out", str(d), "--no-plot", *args],
                       check=True, cwd=ROOT, capture_output=True, text=True)
        paths[name] = d / "cycles.csv"
    return paths


@pytest.mark.slow
@pytest.mark.parametrize("run", list(RUNS))
def test_recorded_runs_bit_exact(lib, configs, recorded, run):
    total = 0
    for model in MODELS:
        cmp, matches = replay(recorded[run], lib, configs, model)
        cmp.check()
        total += cmp.n
        if model == "pressure":
            # the replay is the loop's: the recorded v and predicted state are reproduced exactly
            assert matches["v"] == matches["updates"] > 250
            assert matches["pred"] >= matches["updates"] - 8
    print(f"{run}: {total} values compared, 0 differences")
