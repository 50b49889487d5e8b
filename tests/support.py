"""What the tests share: paths, valve values, a tiny hand-made tree, a random tree, the scripted
sensor node and virtual buses that the ``conftest`` closes after every test.

The tiny tree is a relay-like partition of the clutch box X (axis-aligned
splits only): FILL when e > 0.3 mm (HOLD once v > 0.05 m/s), VENT when
e < -0.3 mm (HOLD once v < -0.03 m/s), HOLD in between, and an *infeasible*
leaf for r > 23.5 mm. It carries the problem hash of ``configs/clutch.toml``
so the runtime accepts it; it is good enough to close the loop on the plant
emulator (coarse tracking) for the watchdog and fault tests, which must not
depend on the shipped tree.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Optional

import can
import numpy as np

from dbc.codec import FrameDecoder, FrameEncoder, FrameError
from runtime.config import load_problem_config
from runtime.contract import Valve
from runtime.controllers import Controller, Decision
from runtime.coordinates import AxisOffset
from runtime.tree import LEAF_BOUNDARY, LEAF_INFEASIBLE, LEAF_OK, TreeArtifact, no_move_value

ROOT = Path(__file__).resolve().parents[1]
CLUTCH_TOML = ROOT / "configs" / "clutch.toml"
RUNTIME_TOML = ROOT / "configs" / "runtime.toml"
SHIPPED_TREE = ROOT / "trees" / "clutch.npz"
VENT, HOLD, FILL = int(Valve.VENT), int(Valve.HOLD), int(Valve.FILL)


def tiny_tree(problem_hash: str | None = None, config: Path = CLUTCH_TOML, horizon: int | None = None,
              box=None) -> TreeArtifact:
    """The tiny tree described in the module docstring (``problem_hash`` overrides the real one)."""
    prob = load_problem_config(config)
    n_h = int(prob.problem.get("horizon", 10)) if horizon is None else horizon
    # (kind, payload): ("split", dim, value, left, right) or ("leaf", u, status)
    spec = ("split", 3, 0.0235,
            ("split", 0, -3e-4,
             ("split", 1, -0.03, ("leaf", HOLD, LEAF_OK), ("leaf", VENT, LEAF_OK)),
             ("split", 0, 3e-4,
              ("leaf", HOLD, LEAF_OK),
              ("split", 1, 0.05, ("leaf", FILL, LEAF_OK), ("leaf", HOLD, LEAF_OK)))),
            ("leaf", 0, LEAF_INFEASIBLE))
    split_dim, split_value, left, right = [], [], [], []
    leaves: list[tuple[int, int]] = []

    def emit(node) -> int:
        i = len(split_dim)
        split_dim.append(-1)
        split_value.append(0.0)
        left.append(-1)
        right.append(-1)
        if node[0] == "leaf":
            left[i] = len(leaves)
            leaves.append((node[1], node[2]))
            return i
        _, dim, value, lo, hi = node
        split_dim[i] = dim
        split_value[i] = value
        left[i] = emit(lo)
        right[i] = emit(hi)
        return i

    emit(spec)
    u = np.array([lf[0] for lf in leaves])
    status = np.array([lf[1] for lf in leaves])
    seq = np.repeat(u[:, None], n_h, axis=1)
    lo, hi = (prob.box_lo, prob.box_hi) if box is None else box
    return TreeArtifact.from_arrays(
        split_dim=split_dim, split_value=split_value, left=left, right=right,
        box_lo=lo, box_hi=hi, leaf_u=u, leaf_sequence=seq,
        leaf_eps=np.zeros(len(leaves)), leaf_tolerance=np.full(len(leaves), 1e-3), leaf_status=status,
        param_names=["e", "v", "p_A", "r"], param_units=["m", "m/s", "Pa", "m"],
        levels=list(prob.levels), problem_hash=problem_hash or prob.problem_hash(),
        settings_hash="0" * 64, settings={}, problem={"plant": prob.plant, "problem": prob.problem},
        stats={"note": "tiny hand-made test tree"})


def write_tiny_tree(path: Path, **kwargs) -> Path:
    tiny_tree(**kwargs).save(path)
    return path


def random_tree(seed: int = 0, n: int = 3, n_leaves: int = 60, N: int = 4, levels=(1, 2, 3),
                coordinates=None) -> TreeArtifact:
    """A random k-d tree over [0, 1] x [-2, 2] x ... built by repeated leaf splits (of the
    partition box of ``coordinates``, a :class:`runtime.coordinates.AxisOffset`, if given)."""
    rng = np.random.default_rng(seed)
    lo = np.array([0.0, -2.0, 10.0][:n])
    hi = np.array([1.0, 2.0, 20.0][:n])
    zlo, zhi = (lo, hi) if coordinates is None else coordinates.image_box(lo, hi)
    nodes = [{"lo": zlo.copy(), "hi": zhi.copy(), "dim": -1, "val": 0.0, "kids": None}]
    leaves = [0]
    while len(leaves) < n_leaves:
        i = leaves.pop(int(rng.integers(len(leaves))))
        d = int(rng.integers(n))
        a, b = nodes[i]["lo"][d], nodes[i]["hi"][d]
        v = float(a + (b - a) * rng.uniform(0.2, 0.8))
        nodes[i]["dim"], nodes[i]["val"] = d, v
        kids = []
        for side in (0, 1):
            clo, chi = nodes[i]["lo"].copy(), nodes[i]["hi"].copy()
            (chi if side == 0 else clo)[d] = v
            nodes.append({"lo": clo, "hi": chi, "dim": -1, "val": 0.0, "kids": None})
            kids.append(len(nodes) - 1)
            leaves.append(len(nodes) - 1)
        nodes[i]["kids"] = kids
    m = len(nodes)
    leaf_nodes = [i for i in range(m) if nodes[i]["dim"] < 0]
    leaf_of = {node: k for k, node in enumerate(leaf_nodes)}
    L = len(leaf_nodes)
    seq = rng.choice(np.array(levels), size=(L, N)).astype(np.int8)
    draw = rng.random(L)  # a fifth infeasible, a tenth boundary leaves (feasible), the rest ok
    status = np.select([draw < 0.2, draw < 0.3], [LEAF_INFEASIBLE, LEAF_BOUNDARY], LEAF_OK).astype(np.int8)
    seq[status == LEAF_INFEASIBLE] = no_move_value(levels)
    return TreeArtifact.from_arrays(
        split_dim=[nd["dim"] for nd in nodes],
        split_value=[nd["val"] for nd in nodes],
        left=[nd["kids"][0] if nd["kids"] else leaf_of[i] for i, nd in enumerate(nodes)],
        right=[nd["kids"][1] if nd["kids"] else -1 for nd in nodes],
        box_lo=lo, box_hi=hi, leaf_u=seq[:, 0], leaf_sequence=seq,
        leaf_eps=rng.random(L) * 1e-3, leaf_tolerance=np.full(L, 1e-3), leaf_status=status,
        param_names=["a", "b", "c"][:n], param_units=["m", "m/s", "Pa"][:n], levels=levels,
        problem_hash="p" * 64, settings_hash="s" * 64, stats={"build_time_s": 1.5},
        problem={"plant": {"M": 1.0}, "problem": {"horizon": N}}, coordinates=coordinates)


def offset_map(seed: int = 0) -> AxisOffset:
    """c - g(a + b/2) on [0, 1] x [-2, 2] x [10, 20], g through 9 knots from -0.5 to 1.5: a random
    curve a tube can follow (inside [10, 20], rising over 6 knot steps then falling, each step at
    most 1.2 of the width 10: :meth:`AxisOffset.check_shape`)."""
    rng = np.random.default_rng(seed)
    steps = rng.uniform(0.1, 1.2, 8) * np.array([1, 1, 1, 1, 1, 1, -1, -1])
    values = 11.0 + np.concatenate([[0.0], np.cumsum(steps)])
    return AxisOffset(axis=2, weights=[1.0, 0.5, 0.0], t0=-0.5, dt=0.25, values=values,
                      name="dc", unit="Pa", description="c - g(a + b/2)")


# --------------------------------------------------------------------------- a fake controller
class FixedController(Controller):
    """An online stand-in (no domain): always the move ``u``, feasible or not (or from a
    boundary leaf); records every x~ it is given (``seen``) and its resets; raises while
    ``fail`` is set. ``predicts_delay=False``: the loop gives it the measured state."""

    name = "fixed"

    def __init__(self, u: int = HOLD, feasible: bool = True, boundary: bool = False, *,
                 predicts_delay: bool = True) -> None:
        self.u, self.feasible, self.boundary = u, feasible, boundary
        self.predicts_delay = predicts_delay
        self.fail = False
        self.seen: list[list[float]] = []
        self.resets = 0

    def decide(self, xt) -> Decision:
        if self.fail:
            raise RuntimeError("broken")
        self.seen.append(list(xt))
        return Decision(self.u, -1, 0, False, self.feasible, self.boundary)

    def reset(self) -> None:
        self.resets += 1


# --------------------------------------------------------------------------- the scripted node
TS = 0.01
P_HOLD = 3.9e5      # about the holding pressure at mid stroke
P_0 = 101300.0      # atmospheric pressure [Pa]
MM = 1e-3           # one millimetre [m]

#: virtual buses opened by :func:`virtual_bus`; the conftest shuts them down after every test
OPEN_BUSES: list[can.BusABC] = []


def virtual_bus(channel: str, **kwargs: object) -> can.BusABC:
    """A python-can ``virtual`` bus on ``channel`` (``kwargs``: further bus arguments, e.g.
    ``preserve_timestamps=True``), shut down by the conftest after the test."""
    bus = can.Bus(interface="virtual", channel=channel, **kwargs)
    OPEN_BUSES.append(bus)
    return bus


class ScriptedNode:
    """Plant + TCU stand-in on its own bus: sends sensor frames through the DBC codec and reads
    back what the loop sends, each frame tagged with the loop time given to :meth:`collect`.

    ``lenient``: a decoder that accepts every frame (no counter window, no resynchronisation).
    """

    def __init__(self, bus: can.BusABC, *, lenient: bool = False) -> None:
        self.bus = bus
        self.enc = FrameEncoder()
        self.dec = FrameDecoder(max_delta_counter=15, sync_frames=0) if lenient else FrameDecoder()
        self.tagged_valves: list[tuple[float | None, int]] = []   # (loop time of the cycle, ValveState)
        self.tagged_status: list[tuple[float | None, dict]] = []
        self.sent: list[can.Message] = []

    @property
    def valves(self) -> list[int]:
        return [u for _, u in self.tagged_valves]

    @property
    def status(self) -> list[dict]:
        return [s for _, s in self.tagged_status]

    def send(self, name: str, signals: dict, counter: int | None = None) -> can.Message:
        msg = self.enc.encode(name, signals, counter=counter)
        self.bus.send(msg)
        self.sent.append(msg)
        return msg

    def sample(self, y: float, r: float, p_a: float = P_HOLD, p_b: float = P_0, *, position: bool = True,
               counter: int | None = None, truth_v: float | None = None) -> can.Message | None:
        """One sample: reference, position (unless ``position`` is false), pressures, and the
        plant truth if ``truth_v`` is given; returns the position frame."""
        self.send("ClutchReference", {"Reference": r})
        pos = self.send("ClutchPosition", {"Position": y}, counter) if position else None
        self.send("ClutchPressure", {"PressureA": p_a, "PressureB": p_b})
        if truth_v is not None:
            self.send("PlantTruth", {"Velocity": truth_v, "FrictionState": 0.0, "AppliedValve": 2})
        return pos

    def collect(self, t: float | None = None) -> list[int]:
        """Read every frame the loop sent so far, tagged with loop time ``t``; returns the valves."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            try:
                f = self.dec.decode(msg)
            except FrameError:
                continue
            if f.name == "ValveCommand":
                self.tagged_valves.append((t, int(f.signals["ValveState"])))
            elif f.name == "ControllerStatus":
                self.tagged_status.append((t, dict(f.signals)))
        return self.valves

    def valve_at(self, t: float) -> list[int]:
        """The valve states sent in the cycle collected at loop time ``t``."""
        return [u for tt, u in self.tagged_valves if tt is not None and abs(tt - t) < 1e-9]


# --------------------------------------------------------------------------- reference preview
def preview_problem(problem, preview: str = "linear"):
    """``problem`` (a :class:`runtime.config.ProblemConfig`) with ``[problem] preview`` (L = N):
    x~ gets dr = r_N - r (any change within the range of r) as its 5th entry."""
    import dataclasses

    span = problem.box_hi[3] - problem.box_lo[3]
    return dataclasses.replace(problem, preview=preview, problem={**problem.problem, "preview": preview},
                               box_lo=problem.box_lo + (-span,), box_hi=problem.box_hi + (span,))


def tiny_preview_tree(problem, dr_split: float = 0.005) -> TreeArtifact:
    """The tiny tree with a 5th axis dr = r_N - r (``problem``: a :func:`preview_problem`): below
    ``dr_split`` the tiny tree's leaves, above it one FILL leaf."""
    base = tiny_tree(box=(problem.box_lo[:4], problem.box_hi[:4]))
    dim, leaf = base.split_dim, base.split_dim < 0
    n_leaves = len(base.leaf_u)
    shift = lambda a: np.where(leaf, a, a + 1)  # noqa: E731 - node indices move down by the new root
    return TreeArtifact.from_arrays(
        split_dim=np.concatenate([[4], dim, [-1]]),
        split_value=np.concatenate([[dr_split], base.split_value, [0.0]]),
        left=np.concatenate([[1], shift(base.left), [n_leaves]]),
        right=np.concatenate([[len(dim) + 1], shift(base.right), [-1]]),
        box_lo=problem.box_lo, box_hi=problem.box_hi, leaf_u=np.append(base.leaf_u, FILL),
        leaf_sequence=np.vstack([base.leaf_sequence, np.full((1, base.leaf_sequence.shape[1]), FILL)]),
        leaf_eps=np.zeros(n_leaves + 1), leaf_tolerance=np.full(n_leaves + 1, 1e-3),
        leaf_status=np.append(base.leaf_status, LEAF_OK),
        param_names=["e", "v", "p_A", "r", "dr"], param_units=["m", "m/s", "Pa", "m", "m"],
        levels=list(problem.levels), problem_hash=problem.problem_hash(), settings_hash="0" * 64,
        settings={}, problem={"plant": problem.plant, "problem": problem.problem},
        stats={"note": "tiny hand-made test tree with preview"})


# --------------------------------------------------------------------------- separate processes
def console_command(tool: str, *args: object) -> list[str]:
    """The command line of one of our console scripts (the venv's, else ``python -m``)."""
    exe = Path(sys.executable).parent / tool
    if exe.exists():
        return [str(exe), *map(str, args)]
    module = {"qempc-runtime": "runtime", "qempc-hil": "hil", "qempc-plant": "plant_emulator"}[tool]
    return [sys.executable, "-m", module, *map(str, args)]


def wait_for_file(path: Path, min_size: int, timeout: float) -> None:
    """Wait until ``path`` holds at least ``min_size`` bytes (AssertionError after ``timeout`` s)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size >= min_size:
            return
        time.sleep(0.2)
    raise AssertionError(f"{path} did not appear within {timeout} s")


def three_processes(bus: list[str], tree: Path, tmp_path: Path) -> None:
    """The controller, the plant and the TCU as separate processes on one bus (any
    python-can interface that crosses processes); functional checks of what each wrote."""
    cycles, rt_log = tmp_path / "cycles.csv", tmp_path / "runtime.asc"
    # the TCU plays on wall time while the lockstep plant's time runs slower in the VM:
    # let the runtime coast over missing frames instead of going failsafe at every 10 ms deadline
    rt_cfg = tmp_path / "runtime.toml"
    rt_cfg.write_text("[watchdog]\nClutchPosition = 1000\nClutchPressure = 1000\nClutchReference = 1000\n")
    runtime = subprocess.Popen(console_command("qempc-runtime", "run", "--tree", tree, "--runtime-config", rt_cfg,
                                    "--cycle-log", cycles, "--bus-log", rt_log, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs = [runtime]
    try:
        wait_for_file(cycles, 200, 300)            # the runtime is up (its watchdog cycles are logged)
        tcu = subprocess.Popen(console_command("qempc-hil", "play", "--profile", "clutch-typical",
                                    "--duration", 3600, *bus),
                               cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(tcu)
        plant = subprocess.Popen(console_command("qempc-plant", "serve", "--clock", "lockstep", "--answer-timeout", 5,
                                      "--duration", 1.0, "--out", tmp_path / "plant", "--no-plot",
                                      "--bus-log", "plant.asc", *bus),
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(plant)
        p_out, p_err = plant.communicate(timeout=900)
        assert plant.returncode == 0, p_err
        for p in (tcu, runtime):
            p.send_signal(signal.SIGTERM)
        t_out, t_err = tcu.communicate(timeout=300)
        r_out, r_err = runtime.communicate(timeout=300)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert tcu.returncode == 130, t_err     # SIGTERM before its --duration: interrupted (stopped_status)
    assert runtime.returncode == 0, r_err
    summary = json.loads(r_out)
    assert set(summary["rejections"]) <= {"unknown_id"}
    # every position frame came through (the VM's lockstep plant may take a coasting cycle's
    # command as its answer, so two frames can queue: the older one is superseded, not lost)
    c = summary["counters"]
    assert c["triggered_cycles"] + c["superseded_position_frames"] >= 95, c
    from runtime.cyclelog import load_cycle_record

    rows = load_cycle_record(cycles)
    assert len(rows["cycle"]) == summary["counters"]["cycles"]    # nothing lost at SIGTERM
    assert np.count_nonzero((rows["mode"] == 1) & (rows["trigger"] == 1)) >= 50   # controlled cycles
    assert np.nanmax(rows["r"]) >= 0.001                          # the TCU's reference arrived
    plant_summary = json.loads((tmp_path / "plant" / "summary.json").read_text())
    assert plant_summary["node"]["commands_valid"] >= 100         # our ValveCommands reached the plant
    assert plant_summary["node"]["rejections"].get("bad_crc", 0) == 0
    assert plant_summary["clock"]["samples"] == 100
    truth = np.genfromtxt(tmp_path / "plant" / "truth.csv", delimiter=",", names=True)
    assert np.all((truth["y"] >= 0.0) & (truth["y"] <= 0.030))
    assert rt_log.read_text().rstrip().endswith("End TriggerBlock")


def make_loop(problem, config=None, *, tree=None, controller=None, channel: str | None = None,
              lenient: bool = False, **kw):
    """A ControlLoop on a virtual bus with a :class:`ScriptedNode` on the same channel:
    ``controller``, else the explicit controller of ``tree`` (default :func:`tiny_tree`);
    ``config`` default ``RuntimeConfig()``; ``kw`` go to ``ControlLoop``. Returns
    (loop, node, the loop's bus)."""
    from runtime.config import RuntimeConfig
    from runtime.controllers import ExplicitController
    from runtime.loop import ControlLoop

    channel = channel or f"loop-{uuid.uuid4().hex}"
    bus = virtual_bus(channel)
    node = ScriptedNode(virtual_bus(channel), lenient=lenient)
    ctrl = controller if controller is not None else ExplicitController(tree or tiny_tree())
    return ControlLoop(bus, ctrl, problem, config or RuntimeConfig(), **kw), node, bus


# --------------------------------------------------------------------------- the DC motor (a user's own problem)
DC_MOTOR = ROOT / "examples" / "dc_motor"
DC_CONTRACT = DC_MOTOR / "dc_motor.contract.toml"
DC_TOML = DC_MOTOR / "dc_motor.toml"
DC_TREE = DC_MOTOR / "dc_motor.npz"


def dc_contract_variant(directory: Path, old: str, new: str, name: str = "variant.contract.toml") -> Path:
    """A copy of the DC motor's contract table (and its DBC beside it) in ``directory`` with the
    text ``old`` replaced by ``new`` (which must occur: AssertionError otherwise)."""
    text = DC_CONTRACT.read_text()
    assert old in text, f"{old!r} is not in {DC_CONTRACT}"
    (directory / "dc_motor.dbc").write_text((DC_MOTOR / "dc_motor.dbc").read_text())
    path = directory / name
    path.write_text(text.replace(old, new))
    return path


# --------------------------------------------------------------------------- the lockstep bench over a real bus
#: the clutch plant's publication order on the lockstep bench: the trigger (ClutchPosition) last, so that
#: a controller in another process has the sample's pressure when its cycle starts (no sync_wait race)
BENCH_PUBLISH = ("ClutchPressure", "PlantTruth", "ClutchPosition")


def wait_for_text(path: Path, text: str, timeout: float, proc: Optional[subprocess.Popen] = None) -> None:
    """Wait until the file ``path`` contains ``text`` (AssertionError after ``timeout`` s, or when
    ``proc`` ended first)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{proc.args[0]} ended ({proc.returncode}) before {text!r} in {path}: "
                                 f"{path.read_text(errors='replace')[-2000:] if path.exists() else ''}")
        time.sleep(0.1)
    raise AssertionError(f"{text!r} did not appear in {path} within {timeout} s")


def bench_node_config(path: Path, faults=()) -> Path:
    """configs/plant.toml with the plant's frames in :data:`BENCH_PUBLISH` order and ``faults``
    (``InjectedFault`` tables: kind, message, start, stop[, signal, value]) as [[node.faults]]."""
    text = (ROOT / "configs" / "plant.toml").read_text().split("# Injected faults")[0]
    line = 'publish = ["ClutchPosition", "ClutchPressure", "PlantTruth"]'
    assert line in text, "configs/plant.toml: its publish line changed"
    text = text.replace(line, "publish = [" + ", ".join(f'"{m}"' for m in BENCH_PUBLISH) + "]")
    for f in faults:
        text += "\n[[node.faults]]\n" + "".join(
            f"{k} = {json.dumps(v)}\n" for k, v in f.items())
    text += "\n[log]\nmax_bytes = 50000000\nbackups = 20\nflush_every = 100\n"
    path.write_text(text)
    return path


def lockstep_bench(controller: list, ready: str, bus: list[str], out: Path, *, profile: str = "clutch-typical",
                   duration: float = 3.0, plant_faults=(), player_faults=(), answer_timeout: float = 0.5,
                   timeout: float = 900.0) -> dict:
    """A controller process (``controller``: its whole command line, its cycle log in ``out``;
    ``ready``: the text its stderr shows once its bus is open) on the deterministic bench of
    separate processes: ``qempc-plant serve --clock lockstep --wait-for ClutchReference`` (frames
    in :data:`BENCH_PUBLISH` order) and ``qempc-hil play --follow`` (the reference on the plant's
    time). Started in that order, each once the previous one has its bus open; after the plant's
    ``duration`` the player and the controller get SIGTERM. Returns the decoded JSON the three
    printed (``controller``, ``player``; the plant's ``summary.json`` as ``plant``) and the paths."""
    out.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    logs = {name: out / f"{name}.stderr" for name in ("controller", "plant", "player")}

    def start(name: str, cmd: list) -> subprocess.Popen:
        with open(logs[name], "w") as err:
            p = subprocess.Popen([str(c) for c in cmd], cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
        procs.append(p)
        return p

    player_args = []
    for f in player_faults:
        player_args += ["--fault", ":".join(str(f[k]) for k in ("kind", "message", "start", "stop"))]
    try:
        ctrl = start("controller", controller)
        wait_for_text(logs["controller"], ready, 300, ctrl)
        plant = start("plant", console_command(
            "qempc-plant", "serve", "--clock", "lockstep", "--answer-timeout", answer_timeout,
            "--wait-for", "ClutchReference", "--duration", duration, "--out", out / "plant", "--no-plot",
            "-q", "--node-config", bench_node_config(out / "plant.toml", plant_faults), *bus))
        wait_for_text(logs["plant"], "serving the plant on", 300, plant)
        tcu = start("player", console_command(
            "qempc-hil", "play", "--follow", "--follow-timeout", answer_timeout, "--profile", profile,
            "-q", *player_args, *bus))
        p_out, _ = plant.communicate(timeout=timeout)
        assert plant.returncode == 0, logs["plant"].read_text()
        for p in (tcu, ctrl):
            p.send_signal(signal.SIGTERM)
        t_out, _ = tcu.communicate(timeout=300)
        _wake(ctrl, bus)
        c_out, _ = ctrl.communicate(timeout=300)
        assert tcu.returncode == 0, logs["player"].read_text()
        assert ctrl.returncode == 0, logs["controller"].read_text()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return {"controller": _last_json(c_out), "player": _last_json(t_out),
            "plant": json.loads((out / "plant" / "summary.json").read_text()),
            "truth": out / "plant" / "truth.csv", "plant_bus_log": out / "plant" / "bus.blf"}


#: the frame that wakes a stopped controller waiting for its next deadline (an id of no message)
WAKE_ID = 0x7FF


def _wake(proc: subprocess.Popen, bus: list[str], timeout: float = 300.0) -> None:
    """Until ``proc`` ends: a frame of :data:`WAKE_ID` every 0.5 s on ``bus`` (``-i``, ``-c``,
    ``--bus-kwargs k=v``). The Python runtime notices a stop request at its next frame or
    deadline, and the bench's deadline is far (counted as ``unknown_id`` rejections)."""
    kw: dict = {}
    args = list(bus)
    while args:
        key = args.pop(0)
        if key in ("-i", "--interface"):
            kw["interface"] = args.pop(0)
        elif key in ("-c", "--channel"):
            kw["channel"] = args.pop(0)
        elif key == "--bus-kwargs":
            while args and not args[0].startswith("-"):
                k, v = args.pop(0).split("=", 1)
                kw[k] = int(v) if v.isdigit() else v
    end = time.monotonic() + timeout
    with can.Bus(**kw) as wake:
        while proc.poll() is None and time.monotonic() < end:
            try:
                wake.send(can.Message(arbitration_id=WAKE_ID, data=b"\0" * 8, is_extended_id=False))
            except can.CanError:
                pass
            try:
                proc.wait(0.5)
            except subprocess.TimeoutExpired:
                pass


def _last_json(text: str) -> dict:
    """The JSON object a tool printed on stdout (its whole output, else its last line)."""
    try:
        return json.loads(text)
    except ValueError:
        return json.loads(text.strip().splitlines()[-1])


def answers_by_sample(plant_bus_log: Path, sample_time: float = 0.01) -> list[int]:
    """The plant sample at which each ValveCommand arrived at the lockstep plant, in arrival order,
    from its bus log, counting from its publication of sample 0 (commands before it are left out):
    the i-th entry is the sample of the controller's i-th cycle from its first answer to sample 0."""
    import dbc

    cmd_id = dbc.message("ValveCommand").frame_id
    samples, t0 = [], None
    with can.LogReader(str(plant_bus_log)) as reader:
        for msg in reader:
            if not msg.is_rx:
                if t0 is None:             # the plant's own frames: sample 0 (at t = 0) on; the
                    t0 = msg.timestamp     # log's stamps are its simulated time plus an offset
            elif t0 is not None and msg.arbitration_id == cmd_id and not msg.is_extended_id:
                samples.append(int(round((msg.timestamp - t0) / sample_time)))
    return samples
