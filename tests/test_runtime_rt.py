"""Optional real-time settings: refused settings are warned about once and the loop runs."""
from __future__ import annotations

import gc
import logging
import os

import pytest

from runtime import rt
from runtime.config import RtSettings


@pytest.fixture(autouse=True)
def _fresh_warnings():
    rt._warned.clear()
    yield
    rt._warned.clear()


def test_disabled_settings_do_nothing():
    report = rt.apply_rt(RtSettings(enabled=False))
    assert report.applied == [] and report.refused == {}


def test_refused_settings_warn_once_and_do_not_raise(monkeypatch, caplog):
    def no_permission(*args, **kwargs):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", no_permission)
    monkeypatch.setattr(os, "sched_setaffinity", no_permission)
    monkeypatch.setattr(rt, "_mlockall", lambda: (_ for _ in ()).throw(OSError(12, "Cannot allocate memory")))
    settings = RtSettings(enabled=True, priority=50, cpus=(0,), mlockall=True)
    with caplog.at_level(logging.WARNING, logger="runtime.rt"):
        first = rt.apply_rt(settings)
        second = rt.apply_rt(settings)
    assert set(first.refused) == {"sched_fifo", "affinity", "mlockall"}
    assert first.refused["sched_fifo"] == "Operation not permitted"
    assert second.refused == first.refused and first.applied == []
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3                       # once per setting, not per call
    assert any("SCHED_FIFO" in r.getMessage() for r in warnings)


def test_gc_guard_freezes_disables_and_restores():
    assert gc.isenabled()
    guard = rt.GcGuard("freeze", idle_every=2)
    with guard:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        with guard:                                 # re-entrant: the inner exit changes nothing
            pass
        assert not gc.isenabled()
        for _ in range(4):
            guard.idle()
        assert guard.collections == 2
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with rt.GcGuard("keep"):
        assert gc.isenabled()
    with pytest.raises(ValueError):
        rt.GcGuard("sometimes")
