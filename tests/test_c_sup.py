"""The C port of the runtime's supervision and decision logic (ecu/qempc_sup.c, issue 23) decides
as the Python classes do, value for value (doubles compared bit for bit).

(a) closed-loop HIL runs in process (lockstep): every cycle's inputs of the C functions (frames
stored, rejection and E2E counters, the estimator's and predictor's outputs, the tree's decision)
are recorded from the Python loop, replayed through the C cycle API, and every cycle's x~, mode,
fault bits, valve command, record values and status page compared; (b) seeded randomized
sequences for each class.
"""
from __future__ import annotations

import ctypes as C
import dataclasses
import math
import random
import struct
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "ecu"))
import qempc_gen_sup as gen  # noqa: E402

from dbc.codec import E2EStatus  # noqa: E402
from runtime.config import load_problem_config, load_runtime_config  # noqa: E402
from runtime.contract import POSITION, PRESSURE, PREVIEW, REFERENCE, Mode  # noqa: E402
from runtime.controllers import Controller, Decision  # noqa: E402
from runtime.plausibility import CHECKS, PlausibilityCheck  # noqa: E402
from runtime.reference import REFERENCE_CHECKS, ReferenceSupervisor  # noqa: E402
from runtime.state import (PREVIEW_FALLBACKS, DecisionPipeline, FrameStore, PreviewInput,  # noqa: E402
                           StateBuilder)
from runtime.watchdog import SEQUENCE_ERRORS, E2EWatch, MessageWatchdog, RejectionWatch  # noqa: E402

SUPERVISED = (POSITION, PRESSURE, REFERENCE)
INPUTS = {POSITION: 0, PRESSURE: 1, REFERENCE: 2, PREVIEW: 3}
SIGNALS = {POSITION: ("Position", None), PRESSURE: ("PressureA", "PressureB"), REFERENCE: ("Reference", None),
           PREVIEW: ("ReferenceAhead", "PreviewHorizon")}
NAN = math.nan

SHIM = r"""
#include "qempc_sup.h"
#include "qempc_sup_params.h"
const qempc_sup_params_t *t_params(int w) {
    return (w == 0) ? &qempc_sup_params : (w == 1) ? &qempc_sup_params_preview : &qempc_sup_params_var;
}
size_t t_sizeof_sup(void) { return sizeof(qempc_sup_t); }
size_t t_sizeof_cycle(void) { return sizeof(qempc_cycle_t); }
void *t_part(qempc_sup_t *s, int w) {
    switch (w) {
    case 0: return &s->store; case 1: return &s->watchdog; case 2: return &s->rejects; case 3: return &s->e2e;
    case 4: return &s->plaus; case 5: return &s->reference; case 6: return &s->preview; case 7: return &s->builder;
    case 8: return &s->pipeline; default: return &s->sender;
    }
}
void t_plaus_dump(const qempc_plaus_t *pl, double *o) {
    unsigned i;
    for (i = 0u; i < QEMPC_N_CHECKS; i++) { o[i] = (double)pl->counts[i]; }
    o[5] = pl->cusum; o[6] = pl->residual_peak; o[7] = pl->cusum_peak; o[8] = pl->cusum_p;
    o[9] = pl->cusum_p_peak; o[10] = pl->pressure_peak; o[11] = pl->last_position; o[12] = pl->last_pressure;
}
void t_cycle_dump(const qempc_cycle_t *c, double *o) {
    unsigned i;
    o[0] = c->y; o[1] = c->e; o[2] = c->v; o[3] = c->p_a; o[4] = c->p_b; o[5] = c->r; o[6] = c->r_n;
    for (i = 0u; i < 5u; i++) { o[7u + i] = c->xt[i]; }
    o[12] = c->steps; o[13] = c->lost; o[14] = c->u; o[15] = c->leaf; o[16] = c->depth; o[17] = c->faults;
    o[18] = c->triggered; o[19] = c->usable; o[20] = c->has_state; o[21] = c->ood; o[22] = c->n_xt;
    o[23] = c->mode; o[24] = c->clamped; o[25] = c->feasible; o[26] = c->miss; o[27] = c->invalidate_estimator;
}
void t_cycle_set_yv(qempc_cycle_t *c, double y, double v) { c->y = y; c->v = v; }
void t_sup_dump(const qempc_sup_t *s, double *o) {
    unsigned i;
    const qempc_sup_counters_t *n = &s->counters;
    o[0] = n->sequence_failsafe_cycles; o[1] = n->implausible_cycles; o[2] = n->reference_implausible_cycles;
    o[3] = n->reference_capped_cycles; o[4] = n->preview_fallback_cycles; o[5] = n->coasting_cycles;
    o[6] = n->failsafe_cycles; o[7] = n->estimator_resets; o[8] = s->pipeline.recovery.cycles;
    for (i = 0u; i < 3u; i++) { o[9u + i] = s->watchdog.timeouts[i]; o[12u + i] = s->e2e.broken_cycles[i]; }
    for (i = 0u; i < 4u; i++) { o[15u + i] = s->reference.counts[i]; o[19u + i] = s->preview.fallbacks[i]; }
    o[23] = s->preview.previewed; o[24] = s->u_in_flight; o[25] = n->lost_position_frames;
}
"""


class Decision_t(C.Structure):
    _fields_ = [("u", C.c_int32), ("leaf", C.c_int32), ("depth", C.c_int32), ("clamped", C.c_uint8),
                ("feasible", C.c_uint8), ("boundary", C.c_uint8), ("failed", C.c_uint8)]


class Choice_t(C.Structure):
    _fields_ = [("u", C.c_int32), ("faults", C.c_uint16), ("mode", C.c_uint8), ("reserved", C.c_uint8)]


class Page_t(C.Structure):
    _fields_ = [("mode", C.c_uint32), ("fault_bits", C.c_uint32), ("leaf_index", C.c_uint32),
                ("deadline_misses", C.c_uint32), ("compute_time", C.c_double)]


PREDICT_FN = C.CFUNCTYPE(C.c_double, C.c_void_p, C.c_double, C.c_double, C.c_double, C.c_int32, C.c_int32)
P, D, U8, U16, U32, I32, B = C.c_void_p, C.c_double, C.c_uint8, C.c_uint16, C.c_uint32, C.c_int32, C.c_bool
PD, PU32 = C.POINTER(C.c_double), C.POINTER(C.c_uint32)
SIGS = {
    "t_params": (P, [C.c_int]), "t_sizeof_sup": (C.c_size_t, []), "t_sizeof_cycle": (C.c_size_t, []),
    "t_part": (P, [P, C.c_int]), "t_plaus_dump": (None, [P, PD]), "t_cycle_dump": (None, [P, PD]),
    "t_cycle_set_yv": (None, [P, D, D]), "t_sup_dump": (None, [P, PD]),
    "qempc_sup_init": (B, [P, P, PD, PD, U8, PU32, PU32]),
    "qempc_store_put": (None, [P, U32, D, D, D]),
    "qempc_watchdog_check": (U16, [P, P, P, D]),
    "qempc_rejection_watch_check": (U16, [P, P, PU32]),
    "qempc_e2e_watch_check": (U32, [P, PU32]),
    "qempc_plaus_check": (U16, [P, P, B, D, D, I32, I32, D, D]),
    "qempc_plaus_model": (U8, [P, P, D, D, B, D, D, D, I32, I32, PREDICT_FN, P]),
    "qempc_plaus_forget_position": (None, [P]),
    "qempc_reference_init": (B, [P, P, PD, PD]),
    "qempc_reference_check": (U16, [P, P, D, D, PD, C.POINTER(C.c_bool)]),
    "qempc_reference_preview": (U16, [P, D, PD]),
    "qempc_state_builder_init": (None, [P, P, PD, PD, U8]),
    "qempc_state_build": (B, [P, P, D, D, D, D, B, D, PD, C.POINTER(U8)]),
    "qempc_preview_value": (D, [P, P, P, D, D, C.POINTER(C.c_bool)]),
    "qempc_pipeline_reset_due": (B, [P, P]),
    "qempc_pipeline_decide": (None, [P, P, C.POINTER(Decision_t), B, D, C.POINTER(Choice_t)]),
    "qempc_pipeline_fail_safe": (B, [P, P, C.POINTER(Choice_t)]),
    "qempc_pipeline_settle_again": (None, [P, P]),
    "qempc_sender_command": (None, [P, B, U32]),
    "qempc_sender_take_failure": (B, [P]),
    "qempc_sender_status": (B, [P, P, U32, U32, I32, D, U32, B, C.POINTER(Page_t)]),
    "qempc_sender_status_failed": (None, [P, P, C.POINTER(Page_t)]),
    "qempc_sender_status_sent": (None, [P]),
    "qempc_sup_frame": (None, [P, U32, D, D, U32, D]),
    "qempc_sup_read_inputs": (None, [P, P, D, B, PU32, PU32, B]),
    "qempc_sup_estimated": (B, [P, P, B, D, D, U32, D, PREDICT_FN, P]),
    "qempc_sup_coast": (U32, [P, P]),
    "qempc_sup_state_due": (B, [P]),
    "qempc_sup_build_state": (B, [P, P, B, D, D, D]),
    "qempc_sup_controller_reset_due": (B, [P]),
    "qempc_sup_decide": (None, [P, P, C.POINTER(Decision_t)]),
    "qempc_sup_actuate": (None, [P, P, B, B, D]),
}
PARTS = {"store": 0, "watchdog": 1, "rejects": 2, "e2e": 3, "plaus": 4, "reference": 5, "preview": 6,
         "builder": 7, "pipeline": 8, "sender": 9}


def variant_config():
    """A second runtime config: pressure residual on, other actions, coasting allowed."""
    cfg = load_runtime_config(ROOT / "configs" / "runtime.toml")
    return cfg.replace(plausibility__model_pressure=True, controller__out_of_domain="HOLD",
                       controller__infeasible="LEAF", failsafe__resume_cycles=3, failsafe__valve="VENT",
                       watchdog__timeouts={**cfg.watchdog.timeouts, POSITION: 2}, reference__cap=True)


CONFIGS = {0: (ROOT / "configs" / "runtime.toml", ROOT / "configs" / "clutch.toml"),
           1: (ROOT / "configs" / "runtime.toml", ROOT / "configs" / "clutch-preview.toml")}


def configs(which):
    if which == 2:
        return variant_config(), load_problem_config(ROOT / "configs" / "clutch.toml")
    rt, pb = CONFIGS[which]
    return load_runtime_config(rt), load_problem_config(pb)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    out = tmp_path_factory.mktemp("sup")
    sets = [gen.param_set(*configs(0), name="qempc_sup_params"),
            gen.param_set(*configs(1), name="qempc_sup_params_preview"),
            gen.param_set(*configs(2), name="qempc_sup_params_var")]
    gen.generate(out, sets)
    shim = out / "shim.c"
    shim.write_text(SHIM)
    import subprocess
    so = out / "libsup.so"
    subprocess.run(["gcc", *gen.BASE, "-O2", "-fPIC", "-shared", f"-I{gen.ECU}", f"-I{out}",
                    str(gen.ECU / "qempc_sup.c"), str(out / "qempc_sup_params.c"), str(shim), "-o", str(so), "-lm"],
                   check=True)
    dll = C.CDLL(str(so))
    for name, (res, args) in SIGS.items():
        f = getattr(dll, name)
        f.restype, f.argtypes = res, args
    return dll


class Sup:
    """One qempc_sup_t (and a cycle) in C memory."""

    def __init__(self, lib, which, dom=None, n_dom=4):
        self.lib, self.which = lib, which
        self.p = lib.t_params(which)
        self.buf = C.create_string_buffer(lib.t_sizeof_sup())
        self.cyc = C.create_string_buffer(lib.t_sizeof_cycle())
        self.lo = (C.c_double * 5)(*dom[0]) if dom is not None else None
        self.hi = (C.c_double * 5)(*dom[1]) if dom is not None else None
        assert lib.qempc_sup_init(self.buf, self.p, self.lo, self.hi, n_dom, None, None)

    def part(self, name):
        return self.lib.t_part(self.buf, PARTS[name])

    def cycle(self):
        o = (C.c_double * 28)()
        self.lib.t_cycle_dump(self.cyc, o)
        return list(o)

    def dump(self):
        o = (C.c_double * 26)()
        self.lib.t_sup_dump(self.buf, o)
        return list(o)


def bits(x):
    return struct.pack("<d", float(x))


class Compare:
    """Counts the values compared (doubles bit for bit, ints exactly) and collects the differences."""

    def __init__(self):
        self.n = 0
        self.diffs = []

    def eq(self, what, c_value, py_value):
        self.n += 1
        if isinstance(py_value, float) or isinstance(c_value, float):
            same = bits(c_value) == bits(py_value) or (math.isnan(c_value) and math.isnan(py_value))
        else:
            same = c_value == py_value
        if not same and len(self.diffs) < 20:
            self.diffs.append((what, c_value, py_value))
        elif not same:
            self.diffs.append(None)

    def done(self):
        assert self.diffs == [], self.diffs[:20]
        print(f"{self.n} values compared, 0 differences")
        return self.n


def u32(seq):
    return (C.c_uint32 * len(seq))(*seq)


# ---------------------------------------------------------------------------------------- (b)
def _rx_reasons():
    return gen.rx_reasons()


def test_watchdogs_random(lib):
    """MessageWatchdog (with the store's drop), RejectionWatch and E2EWatch over seeded sequences."""
    cmp = Compare()
    reasons = _rx_reasons()
    for which in (0, 2):
        cfg, prob = configs(which)
        rng = random.Random(which + 1)
        s = Sup(lib, which)
        store = FrameStore()
        wd = MessageWatchdog({k: n for k, n in cfg.watchdog.timeouts.items() if k != PREVIEW},
                             cfg.loop.trigger_grace)
        dec = SimpleNamespace(rejections={}, receiver=None, check=lambda name: E2EStatus.OK)
        outcomes = {n: {st: 0 for st in E2EStatus} for n in SUPERVISED}
        dec.receiver = lambda name: SimpleNamespace(outcomes=outcomes[name])
        rej, e2e = RejectionWatch(dec), E2EWatch(dec)
        c_rej = [0] * len(reasons)
        now = 0.0
        for k in range(2500):
            now += 0.01 * rng.choice((1.0, 1.0, 1.0, 0.5, 1.5, 0.97, 1.03))
            for name in SUPERVISED:
                if rng.random() < (0.7 if k % 300 < 150 else 0.2):
                    t = now - rng.choice((0.0, 0.0, 0.001, 0.004))
                    store.put(SimpleNamespace(name=name, signals={}), t)
                    lib.qempc_store_put(s.part("store"), INPUTS[name], 0.0, 0.0, t)
            if rng.random() < 0.1:
                i = rng.randrange(1, len(reasons))
                dec.rejections[reasons[i]] = dec.rejections.get(reasons[i], 0) + 1
                c_rej[i] += 1
            if rng.random() < 0.05:
                outcomes[rng.choice(SUPERVISED)][rng.choice(sorted(SEQUENCE_ERRORS, key=str))] += 1
            py_bits = wd.check(store, now) | rej.check()
            c_bits = (lib.qempc_watchdog_check(s.part("watchdog"), s.p, s.part("store"), now)
                      | lib.qempc_rejection_watch_check(s.part("rejects"), s.p, u32(c_rej)))
            cmp.eq(("bits", k), c_bits, py_bits)
            broken = e2e.check()
            seq = [sum(outcomes[n][st] for st in SEQUENCE_ERRORS) for n in SUPERVISED]
            c_broken = lib.qempc_e2e_watch_check(s.part("e2e"), u32(seq))
            cmp.eq(("broken", k), c_broken, sum(1 << i for i, n in enumerate(SUPERVISED) if n in broken))
        d = s.dump()
        for i, n in enumerate(SUPERVISED):
            cmp.eq(("timeouts", n), int(d[9 + i]), wd.timeouts[n])
            cmp.eq(("broken_cycles", n), int(d[12 + i]), e2e.broken_cycles[n])
    assert cmp.done() > 10000


class FakeComp:
    """A stand-in design model for the pressure residual (deterministic, used by both sides)."""

    delay = 0.005

    def __init__(self):
        self.predictor = self

    @staticmethod
    def predict(y, v, p, u, dt):
        if p > 9.4e5:
            return (y, v, math.inf)
        return (y + v * dt, v * 0.99, p + (u - 2) * 4.0e6 * dt + 1.0e3 * y)


def _c_predict():
    comp = FakeComp()

    def f(_ctx, y0, v0, p0, u0, u):
        y1, v1, p1 = comp.predict(y0, v0, p0, u0, comp.delay)
        return comp.predict(y1, v1, p1, u, 0.01 - comp.delay)[2]

    return PREDICT_FN(f)


def test_plausibility_random(lib):
    """Every check of PlausibilityCheck (stroke, rate with the candidate rule, pressure, stuck, model with
    jumps, latch and the pressure residual), forget_position, the counters and CUSUMs."""
    cmp = Compare()
    cfn = _c_predict()
    for which in (0, 2):
        cfg, prob = configs(which)
        for seed in range(3):
            rng = random.Random(100 * which + seed)
            s = Sup(lib, which)
            pl = PlausibilityCheck(cfg.plausibility, prob, True, FakeComp() if which == 2 else None)
            cpl = s.part("plaus")
            now, y, p_a = 0.0, 0.01, 3.0e5
            for k in range(1500):
                now += 0.01 * rng.choice((1, 1, 1, 2, 0.5))
                steps = rng.choice((1, 1, 1, 1, 2, 0, 3))
                r = rng.random()
                if r < 0.6:
                    y = min(max(y + rng.gauss(0, 4e-4), -0.002), 0.032)
                elif r < 0.75:
                    pass                                   # unchanged to the bit (stuck)
                elif r < 0.85:
                    y = rng.uniform(-0.003, 0.033)         # spike / jump
                elif r < 0.87:
                    y = NAN
                else:
                    y = rng.choice((0.0, 0.0002, 0.0298, 0.030, -0.001, 0.031))
                has_y = rng.random() < 0.9
                u = rng.choice((1, 2, 3))
                p_a = rng.choice((p_a + rng.gauss(0, 2e4), rng.uniform(3e4, 1.05e6), 5e4, 1.0e6))
                p_b = rng.choice((2e5, 4.9e4, 1.0e6, 1.0000001e6))
                py = pl.check(y if has_y else None, now, steps, u, p_a, p_b)
                cb = lib.qempc_plaus_check(cpl, s.p, has_y, y if has_y else NAN, now, steps, u, p_a, p_b)
                cmp.eq(("check", k), cb, py)
                if rng.random() < 0.05:
                    pl.forget_position()
                    lib.qempc_plaus_forget_position(cpl)
                if has_y and not py:
                    dist = rng.choice((rng.gauss(0, 20), rng.gauss(0, 80), 100.0))
                    jump = rng.random() < 0.04
                    v = rng.gauss(0, 0.05)
                    pm = pl.model(dist, now, jump, y, v, p_a, steps, u)
                    cm = lib.qempc_plaus_model(cpl, s.p, dist, now, jump, y, v, p_a, steps, u,
                                               cfn if which == 2 else PREDICT_FN(0), None)
                    cmp.eq(("model", k), cm, 0xFF if pm is None else CHECKS.index(pm))
                o = (C.c_double * 13)()
                lib.t_plaus_dump(cpl, o)
                vals = [pl.counts[c] for c in CHECKS] + [pl.cusum, pl.residual_peak, pl.cusum_peak, pl.cusum_p,
                                                         pl.cusum_p_peak, pl.pressure_peak]
                for i, v in enumerate(vals):
                    cmp.eq(("state", k, i), float(o[i]), float(v))
                lastp = 0xFF if pl.last_position is None else CHECKS.index(pl.last_position)
                cmp.eq(("last_position", k), int(o[11]), lastp)
            assert sum(pl.counts.values()) > 50
    assert cmp.done() > 50000


def test_reference_preview_builder_random(lib):
    """ReferenceSupervisor (range, rate, cap with and without a domain, preview cap), PreviewInput (every
    fallback reason) and StateBuilder (saturation, domain margin, dr)."""
    cmp = Compare()
    for which, dom in ((0, None), (0, "box"), (1, "box"), (2, "box")):
        cfg, prob = configs(which)
        n = 5 if prob.has_preview else 4
        box = (list(prob.box_lo), list(prob.box_hi)) if dom else None
        rng = random.Random(7 + which + (dom is not None))
        s = Sup(lib, which, box, n)
        lo = (C.c_double * 5)(*box[0]) if box else None
        hi = (C.c_double * 5)(*box[1]) if box else None
        rs = ReferenceSupervisor(cfg.reference, prob, box)
        builder = StateBuilder(prob.e_sat, box, cfg.controller.domain_margin)
        pv = PreviewInput(prob.preview_horizon, cfg.watchdog.timeouts[PREVIEW], cfg.loop.trigger_grace)
        store = FrameStore()
        cb = s.part("builder")
        lib.qempc_state_builder_init(cb, s.p, lo, hi, n if box else 0)
        now, r = 0.0, 0.01
        for k in range(2500):
            now += 0.01 * rng.choice((1, 1, 1, 3, 0.5))
            x = rng.random()
            if x < 0.7:
                r += rng.gauss(0, 5e-4)
            elif x < 0.85:
                r = rng.uniform(-0.002, 0.032)
            elif x < 0.87:
                r = NAN
            else:
                r = rng.choice((0.0, 0.0001, 0.024, 0.0245, 0.025, 0.030, 0.0300001))
            pr, pb, pp = rs.check(r, now)
            cr, cp = C.c_double(), C.c_bool()
            cbits = lib.qempc_reference_check(s.part("reference"), s.p, r, now, C.byref(cr), C.byref(cp))
            cmp.eq(("ref", k), (cbits, bool(cp.value)), (pb, pp))
            cmp.eq(("r", k), cr.value, pr)
            if rng.random() < 0.5:      # a preview frame
                ahead = rng.choice((r + rng.gauss(0, 3e-3), NAN, -0.2, 0.06, 0.0, 0.03))
                hz = rng.choice((prob.preview_horizon, prob.preview_horizon, 0.05, prob.preview_horizon + 4e-4))
                t = now - rng.choice((0.0, 0.0, 0.01, 0.02))
                store.put(SimpleNamespace(name=PREVIEW, signals={"ReferenceAhead": ahead, "PreviewHorizon": hz}), t)
                lib.qempc_store_put(s.part("store"), 3, ahead, hz, t)
            r_n, fell = pv.value(store, now, pr)
            cf = C.c_bool()
            cr_n = lib.qempc_preview_value(s.part("preview"), s.p, s.part("store"), now, pr, C.byref(cf))
            cmp.eq(("preview", k), cr_n, r_n)
            cmp.eq(("fell back", k), bool(cf.value), fell)
            r_n2, pb2 = rs.preview(r_n)
            cr2 = C.c_double()
            cmp.eq(("preview cap", k), lib.qempc_reference_preview(s.part("reference"), r_n, C.byref(cr2)), pb2)
            cmp.eq(("r_n", k), cr2.value, r_n2)
            y = rng.choice((pr - rng.gauss(0, 3e-3), pr + 0.01, pr - 0.01))
            v = rng.choice((rng.gauss(0, 0.05), 0.16, -0.06, -0.0551))
            p_a = rng.choice((rng.uniform(1.0e5, 9.6e5), 5.9e4, 9.93e5))
            has_rn = bool(prob.has_preview) or rng.random() < 0.3
            xt, ood = builder.build(y, v, p_a, pr, r_n2 if has_rn else None)
            cx, cn = (C.c_double * 5)(), C.c_uint8()
            cood = lib.qempc_state_build(cb, s.p, y, v, p_a, pr, has_rn, r_n2, cx, C.byref(cn))
            cmp.eq(("ood", k), bool(cood), ood)
            cmp.eq(("n", k), cn.value, len(xt))
            for i, v in enumerate(xt):
                cmp.eq(("xt", k, i), cx[i], v)
        d = s.dump()
        for i, name in enumerate(REFERENCE_CHECKS):
            cmp.eq(("ref count", name), int(d[15 + i]), rs.counts[name])
        for i, name in enumerate(PREVIEW_FALLBACKS):
            cmp.eq(("fallbacks", name), int(d[19 + i]), pv.fallbacks[name])
        cmp.eq("previewed", int(d[23]), pv.previewed)
        assert sum(rs.counts.values()) > 50 and sum(pv.fallbacks.values()) > 50
    assert cmp.done() > 40000


class ScriptedController(Controller):
    name = "scripted"

    def __init__(self):
        self.next = None
        self.resets = 0

    def decide(self, xt):
        if self.next is None:
            raise RuntimeError("scripted failure")
        return self.next

    def reset(self):
        self.resets += 1


def test_pipeline_recovery_random(lib):
    """DecisionPipeline (resolve, settling, controller failure, reset flag, fail_safe, settle_again) and
    Recovery (VENT above y_max, FILL below y_min, no FILL above y_max) over seeded sequences."""
    cmp = Compare()
    for which in (0, 2):
        cfg, prob = configs(which)
        rng = random.Random(31 + which)
        s = Sup(lib, which)
        ctrl = ScriptedController()
        pipe = DecisionPipeline(ctrl, cfg, prob)
        cp = s.part("pipeline")
        resets = 0
        for k in range(10000):
            x = rng.random()
            if x < 0.1:
                pu, pmode, starts = pipe.fail_safe()
                ch = Choice_t()
                cs = lib.qempc_pipeline_fail_safe(cp, s.p, C.byref(ch))
                cmp.eq(("fail_safe", k), (ch.u, ch.mode, bool(cs)), (pu, int(pmode), starts))
                continue
            if x < 0.13:
                pipe.settle_again()
                lib.qempc_pipeline_settle_again(cp, s.p)
                continue
            failed = rng.random() < 0.03
            d = Decision(rng.choice((1, 2, 3, 0)), rng.randrange(-1, 9000), rng.randrange(21),
                         rng.random() < 0.3, rng.random() < 0.8, rng.random() < 0.1)
            ctrl.next = None if failed else d
            ood = rng.random() < 0.15
            y = rng.choice((rng.uniform(-0.001, 0.027), 0.025, 0.02503, 0.0250301, -0.00003, -0.0000301, NAN))
            if lib.qempc_pipeline_reset_due(cp, s.p):
                resets += 1
            pd, pu, pmode, pf = pipe.decide([0.0] * 4, ood, y)
            cd = Decision_t(d.u, d.leaf, d.depth, int(d.clamped), int(d.feasible), int(d.boundary), int(failed))
            ch = Choice_t()
            lib.qempc_pipeline_decide(cp, s.p, C.byref(cd), ood, y, C.byref(ch))
            cmp.eq(("decide", k), (ch.u, ch.mode, ch.faults), (pu, int(pmode), pf))
            cmp.eq(("resets", k), resets, ctrl.resets)
        d = s.dump()
        cmp.eq("recovery cycles", int(d[8]), pipe.recovery.cycles)
        assert pipe.recovery.cycles > 50 and pipe.controller_errors > 50
    assert cmp.done() > 15000


def test_sender_status_random(lib):
    """The status pages (Mode, FaultBits with the pending faults, LeafIndex with NO_LEAF_RAW, ComputeTime,
    DeadlineMisses) and the skip / back-off rule of runtime.sender.Sender, with a bus that fails."""
    import can
    from dbc.codec import FrameEncoder
    from runtime.loop import LoopCounters
    from runtime.sender import Sender, _clutch_status, CommandLink, clutch_link

    cmp = Compare()
    cfg, _ = configs(0)
    rng = random.Random(5)
    pages = []

    def status_signals(*args):
        out = _clutch_status(*args)
        pages.append(out)
        return out

    base = clutch_link()
    link = CommandLink(base.command, base.signal, base.values, base.status, status_signals)
    fails = []

    class Bus:
        def send(self, msg, timeout=None):
            if fails and fails.pop(0):
                raise can.CanError("scripted")

    counters = LoopCounters()
    send = dataclasses.replace(cfg.send, backoff=0.0)
    snd = Sender(Bus(), FrameEncoder(), send, counters, cfg.failsafe_valve, True, link=link)
    s = Sup(lib, 0)
    cs = s.part("sender")
    for k in range(3000):
        outage = (k // 200) % 3 == 1
        fails[:] = [outage and rng.random() < 0.9 for _ in range(3)] + [outage and rng.random() < 0.7] * 2
        errs = counters.send_errors
        sent = snd.send_command(rng.choice((1, 2, 3)))
        nerr = counters.send_errors - errs
        lib.qempc_sender_command(cs, sent is not None, nerr)
        if rng.random() < 0.5:
            cmp.eq(("take", k), bool(lib.qempc_sender_take_failure(cs)), snd.take_failure())
        mode, faults = rng.randrange(6), rng.randrange(1 << 16)
        leaf = rng.choice((-1, 0, 5, 16777214, 16777215, 20000000))
        compute = rng.choice((-1e-6, 0.0, 0.003, 0.07, 0.065535))
        misses = rng.choice((0, 3, 65535, 70000))
        counters.deadline_misses = misses
        before_frames = len(pages)
        before_fails = list(fails)
        snd.send_status(mode, faults, leaf, compute)
        page = Page_t()
        go = lib.qempc_sender_status(cs, s.p, mode, faults, leaf, compute, misses, False, C.byref(page))
        cmp.eq(("status sent", k), bool(go), len(pages) > before_frames)
        if go:
            want = pages[-1]
            got = {"Mode": page.mode, "FaultBits": page.fault_bits, "LeafIndex": page.leaf_index,
                   "ComputeTime": page.compute_time, "DeadlineMisses": page.deadline_misses}
            for key in want:
                cmp.eq(("page", k, key), got[key], want[key])
            frame_fails = before_fails[:2]   # one attempt per page, in order
            if frame_fails and frame_fails[0] or (len(frame_fails) > 1 and frame_fails[1]):
                lib.qempc_sender_status_failed(cs, s.p, C.byref(page))
            else:
                lib.qempc_sender_status_sent(cs)
        cmp.eq(("pending", k), s_pending(lib, cs), snd.pending_faults)
    assert counters.status_skipped > 50
    assert cmp.done() > 10000


def s_pending(lib, cs):
    class Sender_t(C.Structure):
        _fields_ = [("skip", C.c_uint32), ("backoff", C.c_uint32), ("skipped", C.c_uint32),
                    ("pending", C.c_uint16), ("failed", C.c_uint8), ("clean", C.c_uint8)]
    return Sender_t.from_address(cs).pending


# ---------------------------------------------------------------------------------------- (a)
def record_hil(tmp_path, profile, faults=(), preview=False):
    """Run the lockstep HIL in process and record, per cycle, every input of the C functions."""
    import runtime.estimator as est_mod
    import runtime.loop as loop_mod
    import runtime.predictor as pred_mod
    import runtime.controllers as ctrl_mod
    import runtime.sender as sender_mod
    import runtime.watchdog as wd_mod
    from hil.cli import _fault
    from hil.run import RunOptions, run_hil

    mp = pytest.MonkeyPatch()
    cycles, frames, cur = [], [], {}
    loops = []
    orig_handle = loop_mod.ControlLoop._handle

    def handle(self, msg, now):
        before = dict(self.store.updates)
        out = orig_handle(self, msg, now)
        for name, n in self.store.updates.items():
            if name in INPUTS and n != before.get(name, 0):
                f = self.store.frames[name]
                a, b = SIGNALS[name]
                frames.append((INPUTS[name], f.signals[a], f.signals[b] if b else 0.0, f.lost, now))
        return out

    orig_cycle = loop_mod.ControlLoop.cycle

    def cycle(self, now, triggered):
        if not loops:
            loops.append(self)
        cur.clear()
        cur.update(now=now, triggered=bool(triggered), frames=list(frames), valid0=bool(self.estimator.valid),
                   rejections=dict(self.decoder.rejections), deadline_check=self.deadline_check)
        frames.clear()
        row = orig_cycle(self, now, triggered)
        cur["row"] = row
        cycles.append(dict(cur))
        return row

    orig_e2e = wd_mod.E2EWatch.check

    def e2e_check(self):
        out = orig_e2e(self)
        cur["seq"] = [self._errors(n) for n in self.strict]
        return out

    orig_log_fault = loop_mod.ControlLoop.log_fault

    def log_fault(self):
        out = orig_log_fault(self)
        cur.setdefault("log_fault", bool(out))
        return out

    orig_update = est_mod.VelocityEstimator.update

    def update(self, *a, **k):
        v = orig_update(self, *a, **k)
        cur["est"] = (v, self.velocity, self.resets, self.disturbance)
        return v

    orig_extra = est_mod.VelocityEstimator.extrapolate

    def extrapolate(self, steps=1):
        out = orig_extra(self, steps)
        cur["coast"] = (steps, out)
        return out

    orig_pred = pred_mod.DelayCompensation.predict

    def predict(self, *a):
        out = orig_pred(self, *a)
        cur["pred"] = out
        return out

    orig_decide = ctrl_mod.ExplicitController.decide

    def decide(self, xt):
        d = orig_decide(self, xt)
        cur["decision"] = (list(xt), d)
        return d

    orig_reset = ctrl_mod.ExplicitController.reset

    def reset(self):
        cur["reset"] = True
        return orig_reset(self)

    orig_cmd = sender_mod.Sender.send_command

    def send_command(self, u):
        errs = self.counters.send_errors
        out = orig_cmd(self, u)
        cur["sent"] = (out is not None, self.counters.send_errors - errs)
        return out

    orig_status = sender_mod._clutch_status

    def status(*args):
        out = orig_status(*args)
        cur.setdefault("status", (args, out))
        return out

    for obj, name, f in ((loop_mod.ControlLoop, "_handle", handle), (loop_mod.ControlLoop, "cycle", cycle),
                         (wd_mod.E2EWatch, "check", e2e_check), (loop_mod.ControlLoop, "log_fault", log_fault),
                         (est_mod.VelocityEstimator, "update", update),
                         (est_mod.VelocityEstimator, "extrapolate", extrapolate),
                         (pred_mod.DelayCompensation, "predict", predict),
                         (ctrl_mod.ExplicitController, "decide", decide),
                         (ctrl_mod.ExplicitController, "reset", reset),
                         (sender_mod.Sender, "send_command", send_command), (sender_mod, "_clutch_status", status)):
        mp.setattr(obj, name, f)
    try:
        tree = ROOT / "trees" / ("clutch-preview.npz" if preview else "clutch.npz")
        problem = ROOT / "configs" / ("clutch-preview.toml" if preview else "clutch.toml")
        run_hil(RunOptions(tree=tree, problem=problem, profile=profile, out_dir=tmp_path, clock="lockstep",
                           faults=tuple(_fault(f) for f in faults), plot=False))
    finally:
        mp.undo()
    return loops[0], cycles


def replay(lib, loop, cycles):
    """Drive the C cycle API with the recorded inputs; compare every cycle. Returns (cycles, values)."""
    cmp = Compare()
    reasons = gen.rx_reasons()
    prob = loop.problem
    dom = loop.domain
    s = Sup(lib, 1 if prob.has_preview else 0, dom, len(dom[0]) if dom else 0)
    cyc = s.cyc
    resets_c = 0
    for k, c in enumerate(cycles):
        for msg, v0, v1, lost, t in c["frames"]:
            lib.qempc_sup_frame(s.buf, msg, v0, v1, lost, t)
        rej = u32([c["rejections"].get(r, 0) if i else 0 for i, r in enumerate(reasons)])
        lib.qempc_sup_read_inputs(s.buf, cyc, c["now"], c["triggered"], rej, u32(c["seq"]),
                                  c.get("log_fault", False))
        o = s.cycle()
        usable, triggered = bool(o[19]), bool(o[18])
        cmp.eq(("estimator called", k), usable and triggered, "est" in c)
        if usable and triggered and "est" in c:
            v, vel, resets, dist = c["est"]
            lib.qempc_sup_estimated(s.buf, cyc, c["valid0"], v, vel, resets, dist, PREDICT_FN(0), None)
        elif usable and not triggered and c["valid0"]:
            n = lib.qempc_sup_coast(s.buf, cyc)
            cmp.eq(("coast", k), n, c["coast"][0] if "coast" in c else None)
            if "coast" in c:
                lib.t_cycle_set_yv(cyc, *c["coast"][1])
        if lib.qempc_sup_state_due(cyc):
            pred = c.get("pred")
            cmp.eq(("predicted", k), pred is not None, loop.compensation is not None)
            lib.qempc_sup_build_state(s.buf, cyc, pred is not None, *(pred if pred else (NAN, NAN, NAN)))
        o = s.cycle()
        if o[20]:
            if lib.qempc_sup_controller_reset_due(s.buf):
                resets_c += 1
            cmp.eq(("reset", k), lib.qempc_sup_controller_reset_due(s.buf), c.get("reset", False))
            xt, d = c["decision"]
            for i, v in enumerate(xt):
                cmp.eq(("xt", k, i), o[7 + i], float(v))
            cmp.eq(("n_xt", k), int(o[22]), len(xt))
            cd = Decision_t(d.u, d.leaf, d.depth, int(d.clamped), int(d.feasible), int(d.boundary), 0)
            lib.qempc_sup_decide(s.buf, cyc, C.byref(cd))
        else:
            cmp.eq(("no decision", k), "decision" in c, False)
            lib.qempc_sup_decide(s.buf, cyc, None)
        sent, errs = c["sent"]
        lib.qempc_sender_command(s.part("sender"), sent, errs)
        lib.qempc_sup_actuate(s.buf, cyc, sent, c["deadline_check"], NAN)
        o = s.cycle()
        row = c["row"]._asdict()
        fields = {"y": 0, "e": 1, "v": 2, "p_A": 3, "p_B": 4, "r": 5, "r_N": 6, "lost": 13, "u": 14, "leaf": 15,
                  "depth": 16, "faults": 17, "mode": 23, "clamped": 24, "feasible": 25, "deadline_miss": 26}
        for name, i in fields.items():
            if name in row:
                want = row[name]
                cmp.eq((name, k), o[i] if isinstance(want, float) else int(o[i]), want)
        args, page = c["status"]
        cpage = Page_t()
        go = lib.qempc_sender_status(s.part("sender"), s.p, int(o[23]), int(o[17]), int(o[15]), args[3],
                                     args[4], False, C.byref(cpage))
        cmp.eq(("status", k), bool(go), True)
        got = {"Mode": cpage.mode, "FaultBits": cpage.fault_bits, "LeafIndex": cpage.leaf_index,
               "ComputeTime": cpage.compute_time, "DeadlineMisses": cpage.deadline_misses}
        for key, want in page.items():
            cmp.eq(("page", k, key), got[key], want)
        lib.qempc_sender_status_sent(s.part("sender"))
    d = s.dump()
    n = loop.counters
    for i, name in enumerate(("sequence_failsafe_cycles", "implausible_cycles", "reference_implausible_cycles",
                              "reference_capped_cycles", "preview_fallback_cycles", "coasting_cycles",
                              "failsafe_cycles", "estimator_resets", "recovery_cycles")):
        cmp.eq(("counter", name), int(d[i]), getattr(n, name))
    for i, name in enumerate(SUPERVISED):
        cmp.eq(("timeouts", name), int(d[9 + i]), loop.watchdog.timeouts[name])
    cmp.eq("lost_position_frames", int(d[25]), n.lost_position_frames)
    return len(cycles), cmp.done()


RUNS = {
    "typical": ("clutch-typical", ()),
    "drop-position": ("clutch-typical", ("drop:ClutchPosition:1.0:1.2",)),
}
SLOW_RUNS = {
    "steps": ("steps", ()),
    "random1": ("random:1", ()),
    "repeat-position": ("clutch-typical", ("repeat_counter:ClutchPosition:1.0:1.5",)),
    "drop-reference": ("clutch-typical", ("drop:ClutchReference:1.0:1.3",)),
    "corrupt-pressure": ("clutch-typical", ("corrupt_crc:ClutchPressure:0.8:1.0",)),
    "bias-position": ("clutch-typical", ("bias:ClutchPosition:Position:0.004:1.5:1.6",)),
    "wrong-length": ("clutch-typical", ("wrong_length:ClutchPosition:2.0:2.1",)),
    "preview-typical": ("clutch-typical", ()),
    "preview-drop": ("steps", ("drop:ClutchPreview:1.0:1.3",)),
}


@pytest.mark.slow
@pytest.mark.parametrize("run", sorted(RUNS) + sorted(SLOW_RUNS))
def test_hil_replay(lib, tmp_path, run):
    """(a) A closed-loop run's every cycle, replayed through the C cycle API: 0 differences."""
    profile, faults = {**RUNS, **SLOW_RUNS}[run]
    loop, cycles = record_hil(tmp_path, profile, faults, preview=run.startswith("preview"))
    if run.startswith("preview"):
        assert loop.preview is not None
    n_cycles, n_values = replay(lib, loop, cycles)
    assert n_cycles > 250
    modes = {int(c["row"].mode) for c in cycles}
    assert Mode.RUN in modes
    fault_or = 0
    for c in cycles:
        fault_or |= int(c["row"].faults)
    failsafe = sum(int(c["row"].mode) == Mode.FAILSAFE for c in cycles)
    if faults and not run.startswith("preview"):
        assert failsafe > 0
    print(f"{run}: {n_cycles} cycles, {n_values} values, 0 differences; failsafe cycles {failsafe}, "
          f"fault bits seen 0x{fault_or:04X}, modes {sorted(modes)}")


@pytest.mark.slow
def test_warning_gates(tmp_path):
    """0 warnings: gcc -Wall -Wextra -Wpedantic -Wconversion -Werror, clang -Weverything -Werror,
    arm-none-eabi-gcc for Cortex-M4F and M7 (the core and the generated parameters)."""
    import shutil

    if not all(shutil.which(cc) for cc in ("gcc", "clang", "arm-none-eabi-gcc")):
        pytest.skip("a compiler of the gates is missing")
    gen.generate(tmp_path, [gen.param_set(*configs(0))])
    results = gen.warning_gates(tmp_path)
    assert len(results) == 8 and all(out.strip() == "" for out in results.values())


def test_core_uses_only_math(tmp_path):
    """The core includes only its headers, the C99 integer / bool headers and math.h."""
    import re

    text = (gen.ECU / "qempc_sup.c").read_text() + (gen.ECU / "qempc_sup.h").read_text()
    includes = set(re.findall(r'#include [<"]([^>"]+)[>"]', text))
    assert includes == {"qempc_sup.h", "math.h", "stdbool.h", "stddef.h", "stdint.h", "qempc_e2e.h",
                        "qempc_sup_params.h"}
    assert not re.search(r"\b(malloc|free|printf|calloc|realloc)\s*\(", text)
