"""The velocity Kalman filter against the full 5th-order clutch model."""
from __future__ import annotations

import math

import numpy as np
import pytest

from plant_emulator.params import ClutchParams
from plant_emulator.physics import FILL, HOLD, VENT, full_advance
from runtime.config import EstimatorSettings
from runtime.estimator import VelocityEstimator, discretize, expm

TS = 0.01



def test_discretisation_is_exact():
    # kinematic model (c = 0): the familiar constant-acceleration matrices
    phi, g0, g1, qd = discretize(0.0, TS, 1.0)
    assert phi == pytest.approx(np.array([[1, TS, TS ** 2 / 2], [0, 1, TS], [0, 0, 1]]))
    assert qd[2, 2] == pytest.approx(TS) and qd[0, 0] == pytest.approx(TS ** 5 / 20)
    # damped model: compare with a fine explicit integration of v' = -c v + a0 + s t
    c, a0, a1 = 200.0, 3.0, -5.0
    phi, g0, g1, _ = discretize(c, TS, 1.0)
    y, v, n = 0.0, 0.1, 100_000
    h = TS / n
    for i in range(n):
        t = (i + 0.5) * h
        a = a0 + (a1 - a0) * t / TS
        v_mid = v + 0.5 * h * (-c * v + a)
        y += h * v_mid
        v += h * (-c * v_mid + a)
    pred = phi @ np.array([0.0, 0.1, 0.0]) + g0 * a0 + g1 * (a1 - a0)
    assert pred[0] == pytest.approx(y, rel=1e-6) and pred[1] == pytest.approx(v, rel=1e-6)
    assert expm(np.zeros((3, 3))) == pytest.approx(np.eye(3))


def _simulate(seed=0, noise=5e-6, p_noise=200.0):
    """Full model, 4 s of a valve pattern; samples (y, p_A, p_B) with noise and true v every Ts."""
    prm = ClutchParams().as_array()
    x = np.array([0.0, 0.0, 1.013e5, 1.013e5, 0.0])
    rng = np.random.default_rng(seed)
    pattern = [FILL] * 6 + [HOLD] * 20 + [FILL] * 3 + [HOLD] * 15 + [VENT] * 2 + [HOLD] * 20 + [VENT] * 6 + [HOLD] * 10
    out = []
    for k in range(400):
        out.append((x[0] + rng.normal(0, noise), x[2] + rng.normal(0, p_noise),
                    x[3] + rng.normal(0, p_noise), x[1]))
        full_advance(x, pattern[k % len(pattern)], TS, 1e-4, prm)
    return np.array(out)


@pytest.mark.parametrize("model,limit", [("pressure", 0.003), ("kinematic", 0.008)])
def test_filter_tracks_the_true_velocity_of_the_full_model(problem, model, limit):
    data = _simulate()
    est = VelocityEstimator(EstimatorSettings(model=model), problem)
    v_hat = np.array([est.update(y, pa, pb) for y, pa, pb, _ in data])
    v = data[:, 3]
    err = (v_hat - v)[5:]
    rms = math.sqrt(np.mean(err ** 2))
    diff = np.diff(data[:, 0]) / TS                       # naive differencing for comparison
    rms_diff = math.sqrt(np.mean((diff - v[1:])[5:] ** 2))
    assert est.resets == 0
    assert rms < limit
    if model == "pressure":
        assert rms < 0.5 * rms_diff                       # the model tells where v is at the sample
    assert np.max(np.abs(v)) > 0.05                       # the test trajectory does move


def test_invalidate_reinitialises_safely_and_big_innovations_reset(problem):
    data = _simulate()
    est = VelocityEstimator(EstimatorSettings(), problem)
    for y, pa, pb, _ in data[:50]:
        est.update(y, pa, pb)
    assert est.valid and est.velocity != 0.0
    est.invalidate()                                      # e.g. a position timeout
    assert not est.valid
    y, pa, pb, _ = data[60]
    assert est.update(y, pa, pb) == 0.0                   # restart at rest from the measurement
    assert est.valid and est.position == pytest.approx(y)
    assert est.snapshot() == (pytest.approx(y), 0.0, 0.0)
    # an impossible jump of the position (sensor fault) re-initialises instead of diverging
    est.update(y + 0.01, pa, pb)
    assert est.resets == 1 and est.velocity == 0.0


def test_lost_samples_are_predicted_over(problem):
    data = _simulate()
    est = VelocityEstimator(EstimatorSettings(), problem)
    errs = []
    for k, (y, pa, pb, v) in enumerate(data):
        if k % 3 == 1:                                    # every third frame lost
            continue
        steps = 2 if k % 3 == 2 else 1
        errs.append(est.update(y, pa, pb, steps=steps) - v)
    assert est.resets == 0
    assert math.sqrt(np.mean(np.square(errs[5:]))) < 0.02
    y, v = est.extrapolate(2)
    assert y == pytest.approx(est.position + 2 * TS * est.velocity)
