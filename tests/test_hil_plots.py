"""The closed-loop figure (what the valves did), ``qempc-hil describe`` and the ``play`` status line."""
from __future__ import annotations

import uuid

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from hil import plots  # noqa: E402
from hil.cli import main, play_status  # noqa: E402
from hil.metrics import compute_metrics  # noqa: E402
from hil.profiles import resolve_profile  # noqa: E402
from hil.recorder import COLUMNS  # noqa: E402
from hil.report import CYCLE_COLUMN_UNITS, METRIC_UNITS, TRUTH_COLUMN_UNITS, describe_outputs  # noqa: E402
from plant_emulator.recorder import COLUMNS as TRUTH_COLUMNS  # noqa: E402
from runtime.contract import Mode, Valve  # noqa: E402
from runtime.cyclelog import COLUMNS as LOOP_COLUMNS  # noqa: E402

N = 200  # cycles of 10 ms


def record(shift: int = 0) -> tuple[dict, dict]:
    """A synthetic bench run: cycles (every column of hil.recorder.COLUMNS) and a 1 kHz truth."""
    k = np.arange(N)
    t = 0.01 * k
    u = np.array([Valve.FILL] * 50 + [Valve.HOLD] * 50 + [Valve.VENT] * 50 + [Valve.HOLD] * 50, float)
    u = np.roll(u, shift)
    mode = np.full(N, float(Mode.RUN))
    mode[:2] = Mode.INIT
    mode[120:130] = Mode.FAILSAFE
    y = 0.02 * (1 - np.exp(-t / 0.3))
    cyc = {c: np.zeros(N) for c in COLUMNS}
    cyc.update(cycle=k.astype(float), t=t, wall=1.7e9 + t, trigger=np.ones(N), y=y, r=np.full(N, 0.02),
               e=0.02 - y, v=np.gradient(y, t), v_true=np.gradient(y, t), p_A=1e5 + 3e5 * (t / t[-1]),
               p_B=np.full(N, 1.013e5), u=u, mode=mode, feasible=np.ones(N), leaf=k.astype(float),
               depth=np.full(N, 16.0), compute_us=np.full(N, 20.0), latency_ms=np.full(N, 0.3),
               period_ms=np.full(N, 10.0), u_applied=u)
    for c in ("y_pred", "e_pred", "v_pred", "p_A_pred"):
        cyc[c] = np.full(N, np.nan)
    tt = np.arange(10 * N) * 1e-3
    truth = {"t": tt, "y": 0.02 * (1 - np.exp(-tt / 0.3)), "p_A": 1e5 + 3e5 * tt / tt[-1],
             "w_v": np.where(tt < 0.5, 12.5e-3, 0.0)}
    return cyc, truth


def _ylabels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in fig.axes]


def test_comparison_figure_has_position_flow_pressure_a_valve_panel_each_and_the_mode():
    runs = {name: dict(zip(("cycles", "truth"), record(shift))) for name, shift in
            (("explicit", 0), ("exact", 10), ("relay", 20))}
    traces = plots.comparison_traces(runs)
    assert [t.name for t in traces] == ["exact", "relay", "explicit"]  # explicit's red line on top
    fig = plots.closed_loop_figure(traces, y_max=0.025, title="test")
    try:
        axes = fig.axes
        assert len(axes) == 3 + 3 + 1
        labels = _ylabels(fig)
        assert labels[:3] == [plots.PANEL_LABELS[k] for k in ("position", "flow", "pressure")]
        assert "[mm]" in labels[0] and "[g/s]" in labels[1] and "[bar abs]" in labels[2]
        assert labels[3:6] == ["valve\nexact", "valve\nrelay", "valve\nexplicit"]
        assert labels[6] == plots.PANEL_LABELS["mode"] and axes[6].get_xlabel() == "time [s]"
        for ax in axes[3:6]:
            assert [t.get_text() for t in ax.get_yticklabels()] == ["VENT", "HOLD", "FILL"]
            assert list(ax.get_yticks()) == [1, 2, 3]
        assert [t.get_text() for t in axes[6].get_yticklabels()] == [m.name for m in Mode]
        assert {"RUN", "FAILSAFE"} <= {t.get_text() for t in axes[6].get_yticklabels()}
        # the data in display units: position mm, pressure bar, the valve commands as sent
        cyc, truth = runs["explicit"]["cycles"], runs["explicit"]["truth"]
        explicit_y = [ln for ln in axes[0].get_lines() if ln.get_label() == "explicit"][0]
        np.testing.assert_allclose(explicit_y.get_ydata(), 1e3 * truth["y"])
        np.testing.assert_allclose(axes[2].get_lines()[-1].get_ydata(), 1e-5 * truth["p_A"])
        assert axes[2].get_lines()[-1].get_ydata().max() == pytest.approx(4.0)
        np.testing.assert_array_equal(axes[5].get_lines()[0].get_ydata(), cyc["u"])
        # legend: the controllers, then the reference and y_max; outside the data (right of the axes)
        legend = axes[0].get_legend()
        assert [t.get_text() for t in legend.get_texts()] == ["exact", "relay", "explicit", "reference r",
                                                               "$y_{max}$"]
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        assert legend.get_window_extent(renderer).x0 >= axes[0].get_window_extent(renderer).x1
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_plot_comparison_and_figure2_write_pngs(tmp_path):
    cyc, truth = record()
    runs = {"explicit": {"cycles": cyc, "truth": truth}, "exact": {"cycles": record(5)[0], "truth": None}}
    png = plots.plot_comparison(runs, tmp_path / "cmp" / "comparison.png", title="two")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    one = plots.plot_figure2(cyc, tmp_path / "figure2.png", truth=None, flow=lambda p_a, u: 1e-3 * u)
    assert one.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_single_run_without_truth_draws_the_measured_data_and_the_flow_of_the_commands():
    cyc, _ = record()
    fig = plots.closed_loop_figure([plots.Trace("explicit QNMPC", "r", cyc, None)],
                                   flow=lambda p_a, u: 1e-3 * u)
    try:
        assert len(fig.axes) == 5
        ax_y, ax_w, ax_p, ax_v, ax_m = fig.axes
        assert ax_v.get_ylabel() == "valve\nexplicit QNMPC"
        np.testing.assert_allclose(ax_y.get_lines()[0].get_ydata(), 1e3 * cyc["y"])
        np.testing.assert_allclose(ax_w.get_lines()[0].get_ydata(), cyc["u"])  # 1e3 g/kg * 1e-3 u kg/s
        np.testing.assert_allclose(ax_p.get_lines()[0].get_ydata(), 1e-5 * cyc["p_A"])
        assert ax_m.get_lines()[0].get_ydata()[125] == Mode.FAILSAFE  # one controller: no offset
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


# --------------------------------------------------------------------------- describe
def _described(text: str, names, header: str) -> dict[str, str]:
    """{name: the rest of its line} of a section of describe_outputs()."""
    section = text.split(header, 1)[1].split("\n\n", 1)[0].splitlines()[1:]
    rows = {ln.split()[0]: ln for ln in section}
    assert list(rows) == list(names)
    return rows


@pytest.mark.parametrize("argv", [["run", "--describe"], ["describe"]])
def test_describe_lists_every_column_and_metric_with_units(argv, capsys):
    if argv[0] == "run":
        with pytest.raises(SystemExit) as exc:  # like --version: no other argument needed
            main(argv)
        assert exc.value.code == 0
    else:
        assert main(argv) == 0
    out = capsys.readouterr().out
    assert out == describe_outputs()
    assert "(undocumented)" not in out
    rows = _described(out, COLUMNS, "cycles.csv:")
    assert set(LOOP_COLUMNS) <= set(rows) and len(COLUMNS) == len(LOOP_COLUMNS) + 2
    assert rows["p_A"].split()[1] == "Pa" and rows["latency_ms"].split()[1] == "ms"
    assert "1 VENT, 2 HOLD, 3 FILL" in rows["u"] and "2 FAILSAFE" in rows["mode"]
    assert "32 OUT_OF_DOMAIN" in rows["faults"]
    _described(out, TRUTH_COLUMNS, "truth.csv:")
    rows = _described(out, METRIC_UNITS, "metrics.json:")
    assert rows["tracking_rms_m"].split()[1] == "m" and rows["compute_time_us"].split()[1] == "us"
    # r_N: the column of a preview problem's record (runtime.cyclelog.columns(True))
    assert set(CYCLE_COLUMN_UNITS) == set(COLUMNS) | {"r_N"} and set(TRUTH_COLUMN_UNITS) == set(TRUTH_COLUMNS)


def test_every_metric_key_is_described():
    cyc, truth = record()
    keys = set(compute_metrics(cyc, {**truth, "v": truth["y"]})) | {"profile", "clock", "controller",
                                                                     "velocity_source"}
    assert keys == set(METRIC_UNITS)


# --------------------------------------------------------------------------- play status line
class _Player:
    profile = resolve_profile("clutch-typical")
    sent, send_errors = 101, 0

    class bus:
        channel_info = "Virtual bus channel x"


def test_play_status_line_names_profile_time_reference_in_mm_and_frames():
    line = play_status(_Player(), 1.0, 3.0)
    r = 1e3 * _Player.profile.value(1.0)
    assert line == (f"clutch-typical  t=1.00 / 3.00 s  r={r:.2f} mm  sent 101 ClutchReference on "
                    "Virtual bus channel x")
    p = _Player()
    p.send_errors = 2
    assert ", send errors 2 on" in play_status(p, 1.0, 3.0)


@pytest.mark.slow  # real time / signals: make test-slow (make test stays under 2 min)
def test_play_prints_a_status_line_a_second_unless_quiet(capsys):
    channel = f"play-{uuid.uuid4().hex}"
    args = ["play", "--duration", "1.3", "--interface", "virtual", "--channel", channel]
    assert main(args) == 0
    err = capsys.readouterr().err
    status = [ln for ln in err.splitlines() if "ClutchReference on" in ln]
    assert len(status) == 1 and status[0].startswith("clutch-typical  t=1.0")
    assert " / 1.30 s  r=" in status[0] and " mm  sent " in status[0]
    assert main(args + ["--quiet"]) == 0
    assert "ClutchReference on" not in capsys.readouterr().err
