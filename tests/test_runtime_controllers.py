"""Controllers: the explicit tree controller, the entry-point registry and tree verification."""
from __future__ import annotations

import subprocess
import sys
import tomllib

import numpy as np
import pytest

from qempc.cli import extra_providing

from runtime.config import ControllerSettings
from runtime import controllers
from runtime.artifact import load_tree
from runtime.controllers import (Controller, ControllerContext, Decision, ExplicitController,
                                 controller_class, create_controller, known_controllers, register_controller)
from runtime.errors import ArtifactError, ArtifactMismatch, ControllerError
from support import CLUTCH_TOML, FILL, HOLD, ROOT, VENT, tiny_tree, write_tiny_tree



def test_explicit_controller_decides_the_first_move_of_the_leaf_sequence():
    tree = tiny_tree()
    ctrl = ExplicitController(tree)
    d = ctrl.decide([0.004, 0.0, 3e5, 0.01])
    assert isinstance(d, Decision)
    assert d.u == FILL and d.feasible and not d.clamped
    assert d.u == int(tree.leaf_sequence[d.leaf, 0])
    assert d.depth == int(tree.leaf_depth[d.leaf]) == 4
    assert ctrl.decide([-0.004, 0.0, 3e5, 0.01]).u == VENT
    assert ctrl.decide([-0.004, -0.04, 3e5, 0.01]).u == HOLD      # moving fast already: hold
    # outside the box: clamped (v = 0.3 m/s -> 0.15) and flagged
    d = ctrl.decide([0.004, 0.3, 3e5, 0.01])
    assert d.clamped and d.u == HOLD
    # the infeasible region: no move, not feasible
    d = ctrl.decide([0.0, 0.0, 3e5, 0.0239])
    assert not d.feasible and d.u == 0
    assert ctrl.domain == (tuple(tree.box_lo), tuple(tree.box_hi))


def test_explicit_controller_agrees_with_the_tree_on_random_points():
    tree = tiny_tree()
    ctrl = ExplicitController(tree)
    rng = np.random.default_rng(1)
    X = tree.box_lo + rng.random((500, 4)) * (tree.box_hi - tree.box_lo)
    leaves = tree.evaluate_many(X)
    for x, leaf in zip(X, leaves):
        d = ctrl.decide(list(x))
        assert d.leaf == leaf and d.u == tree.leaf_u[leaf]


def test_explicit_controller_flags_the_decisions_of_boundary_leaves():
    from support import random_tree

    from runtime.tree import LEAF_BOUNDARY

    tree = random_tree(31, n_leaves=200)
    ctrl = ExplicitController(tree)
    rng = np.random.default_rng(2)
    X = tree.box_lo + rng.random((500, 3)) * (tree.box_hi - tree.box_lo)
    seen = set()
    for x, leaf in zip(X, tree.evaluate_many(X)):
        d = ctrl.decide(list(x))
        assert d.feasible == bool(tree.leaf_feasible[leaf])
        assert d.boundary == (tree.leaf_status[leaf] == LEAF_BOUNDARY)
        seen.add((d.feasible, d.boundary))
    assert seen == {(True, False), (True, True), (False, False)}


def test_registry_loads_by_name_lazily_and_rejects_unknown_names():
    assert controller_class("explicit") is ExplicitController
    relay = controller_class("relay")
    assert issubclass(relay, Controller) and relay.__module__ == "runtime.relay"
    assert controller_class("runtime.controllers:ExplicitController") is ExplicitController
    with pytest.raises(ControllerError, match="unknown controller 'nope'"):
        controller_class("nope")
    with pytest.raises(ControllerError, match="cannot import"):
        controller_class("no_such_package.mod:Thing")
    with pytest.raises(ControllerError, match="not a runtime.controllers.Controller"):
        controller_class("runtime.config:RuntimeConfig")
    register_controller("mine", "runtime.controllers:ExplicitController")
    try:
        assert controller_class("mine") is ExplicitController and "mine" in known_controllers()
    finally:
        del controllers.REGISTRY._registered["mine"]


def test_the_registry_is_the_entry_point_group():
    from importlib.metadata import entry_points

    group = {ep.name: ep.value for ep in entry_points(group=controllers.ENTRY_POINT_GROUP)}
    assert {"explicit", "relay", "exact", "minlp"} <= set(group)
    assert known_controllers() == dict(sorted(group.items()))
    assert group["explicit"] == "runtime.controllers:ExplicitController"
    with pytest.raises(ControllerError, match="known: exact, explicit, minlp, refined, relay"):
        controller_class("nope")


class _EntryPoint:
    """An entry point of the installed distribution (name, "module:attr", distribution)."""

    def __init__(self, name, value, dist):
        self.name, self.value, self.dist = name, value, dist


def test_a_missing_optional_dependency_names_the_extra_to_install(monkeypatch, tmp_path):
    from importlib.metadata import distribution

    (tmp_path / "needs_numba_ctrl.py").write_text(   # as if numba (the tools extra) were not installed
        "raise ModuleNotFoundError(\"No module named 'numba'\", name='numba')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    dist = distribution("qempc")
    fake = _EntryPoint("fancy", "needs_numba_ctrl:Fancy", dist)
    monkeypatch.setattr(controllers.REGISTRY, "entry_points", lambda: {"fancy": fake})
    with pytest.raises(ControllerError, match=r"controller 'fancy' needs the optional package 'numba', "
                                              r"which is not installed: pip install 'qempc\[tools\]'"):
        controller_class("fancy")
    fake.value = "no_such_module_at_all:Thing"          # a module that is simply missing
    with pytest.raises(ControllerError, match="controller 'fancy': cannot import no_such_module_at_all"):
        controller_class("fancy")
    assert extra_providing(dist, "casadi") == "qempc[minlp]"
    assert extra_providing(dist, "scipy.optimize") == "qempc[tools]"
    assert extra_providing(dist, "numpy") is None


def test_optional_controllers_are_not_imported_unless_selected():
    code = ("import sys, runtime.controllers as c, runtime.loop, runtime.cli; "
            "c.controller_class('explicit'); c.controller_class('relay'); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('partition_tools', 'plant_emulator', 'casadi', 'numba', 'matplotlib', 'scipy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_create_controller_verifies_the_tree(problem, tmp_path):
    path = write_tiny_tree(tmp_path / "tiny.npz")
    ctrl = create_controller(ControllerSettings(), problem, path)
    assert isinstance(ctrl, ExplicitController)
    with pytest.raises(ControllerError, match="needs a tree"):
        create_controller(ControllerSettings(), problem, None)
    relay = create_controller(ControllerSettings(name="relay", options={"relay": {"band_abs": 3e-4}}),
                              problem, None)
    assert relay.settings.band_abs == 3e-4
    assert relay.decide([0.004, 0.0, 3e5, 0.01]).u == FILL


def test_a_tree_for_another_problem_is_refused_with_what_differs(problem, tmp_path):
    # a config whose [plant] differs in one value: the tree built for it must be refused
    data = tomllib.loads(CLUTCH_TOML.read_text())
    other = tmp_path / "other.toml"
    text = CLUTCH_TOML.read_text().replace("F_C = 200.0", "F_C = 250.0")
    assert text != CLUTCH_TOML.read_text()
    other.write_text(text)
    path = write_tiny_tree(tmp_path / "other.npz", config=other)
    with pytest.raises(ArtifactMismatch) as info:
        load_tree(path, problem)
    msg = str(info.value)
    assert "problem hash" in msg and "[plant] F_C: tree 250.0 != config 200.0" in msg
    assert str(path) in msg
    # a different horizon is named as well
    path = write_tiny_tree(tmp_path / "h5.npz", horizon=5, problem_hash=problem.problem_hash())
    with pytest.raises(ArtifactMismatch, match="horizon"):
        load_tree(path, problem)
    # a different box
    lo, hi = list(problem.box_lo), list(problem.box_hi)
    hi[1] = 0.2
    path = write_tiny_tree(tmp_path / "box.npz", box=(lo, hi))
    with pytest.raises(ArtifactMismatch, match="box"):
        load_tree(path, problem)
    assert data["plant"]["F_C"] == 200.0


def test_corrupt_or_missing_artifacts_raise_artifact_error(problem, tmp_path):
    with pytest.raises(ArtifactError, match="no such file"):
        load_tree(tmp_path / "missing.npz", problem)
    path = write_tiny_tree(tmp_path / "t.npz")
    data = bytearray(path.read_bytes())
    (tmp_path / "trunc.npz").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ArtifactError):
        load_tree(tmp_path / "trunc.npz", problem)
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(ArtifactError, match="not an npz"):
        load_tree(tmp_path / "text.npz", problem)


def test_controller_context_and_default_from_config():
    class Fixed(Controller):
        name = "fixed"

        def __init__(self, u=HOLD):
            self.u = u

        def decide(self, xt):
            return Decision(self.u, -1, 0, False, True)

    assert Fixed.from_config(ControllerContext(options={"u": VENT})).decide([0, 0, 0, 0]).u == VENT
    with pytest.raises(ControllerError, match="bad options"):
        Fixed.from_config(ControllerContext(options={"x": 1}))
    with pytest.raises(TypeError):
        Controller()  # abstract


def test_the_registry_helper_resolves_names_targets_and_checks():
    from runtime.registry import Registry

    reg = Registry("qempc.no_such_group", "thing", ControllerError, lambda name, known: f"no {name!r} in {list(known)}")
    assert reg.known() == {}
    with pytest.raises(ControllerError, match="thing target 'nocolon' must be 'module:Class'"):
        reg.register("x", "nocolon")
    reg.register("cfg", "runtime.config:RuntimeConfig")
    assert reg.known() == {"cfg": "runtime.config:RuntimeConfig"}
    assert reg.load("cfg").__name__ == "RuntimeConfig"
    assert reg.load("runtime.config:TS_MAX") == 1.0                      # a target given directly
    with pytest.raises(ControllerError, match=r"no 'other' in \['cfg'\]"):
        reg.load("other")
    with pytest.raises(ControllerError, match="thing 'cfg': runtime.config:RuntimeConfig is no good"):
        reg.load("cfg", lambda obj: "is no good")
    with pytest.raises(ControllerError, match="thing 'runtime.config:Nothing': runtime.config has no Nothing"):
        reg.load("runtime.config:Nothing")
