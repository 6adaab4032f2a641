"""``kcpmpc.core.Registry``: the one registry behind systems, obstacle kinds, controllers, QP
back-ends and predictors."""
import importlib.metadata as metadata

import pytest

from kcpmpc.core import Registry, callable_factory


def one():
    return 1


def two():
    return 2


@pytest.fixture
def registry():
    return Registry("widget", {"plain": one}, group="kcpmpc.test_widgets", check=callable_factory("widget"))


def test_register_replace_and_restore(registry):
    assert registry.register("fancy", two) is two and registry.names() == ["plain", "fancy"]
    registry.register("fancy", two)   # the same value again: fine
    with pytest.raises(ValueError, match=r"^widget 'fancy' is already registered \(test_registry\.two\); "
                                         r"pass replace=True to replace it$"):
        registry.register("fancy", one)
    registry.register("plain", two, replace=True)
    assert registry.get("plain") is two
    registry.unregister("plain")      # a built-in one is restored, not removed
    assert registry.get("plain") is one and registry.is_built_in("plain")
    registry.unregister("fancy")
    registry.unregister("never")      # unknown: ignored
    assert registry.registered() == ["plain"]


def test_bad_names_and_values_are_one_line(registry):
    with pytest.raises(ValueError, match=r"^the widget 'x' needs a callable factory, got 3$"):
        registry.register("x", 3)
    with pytest.raises(ValueError, match=r"^a widget name must be a non-empty string, got ''$"):
        registry.register("", one)
    with pytest.raises(ValueError, match=r"^unknown widget 'plian' \(did you mean 'plain'\?\); known: plain$"):
        registry.get("plian")


def test_entry_points_are_listed_unloaded_and_loaded_on_demand(registry, tmp_path, monkeypatch):
    (tmp_path / "widget_plugin.py").write_text("def made():\n    return 3\nbroken = 5\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    eps = [metadata.EntryPoint("made", "widget_plugin:made", "kcpmpc.test_widgets"),
           metadata.EntryPoint("broken", "widget_plugin:broken", "kcpmpc.test_widgets")]
    real = metadata.entry_points
    monkeypatch.setattr(metadata, "entry_points",
                        lambda **kw: eps if kw.get("group") == "kcpmpc.test_widgets" else real(**kw))
    assert registry.names() == ["plain", "broken", "made"] and "made" not in registry
    assert registry.get("made")() == 3 and "made" in registry
    with pytest.raises(ValueError, match=r"^the entry point 'broken' \(widget_plugin:broken\) of group "
                                         r"'kcpmpc.test_widgets' is not a usable widget: the widget "
                                         r"'broken' needs a callable factory, got 5$"):
        registry.get("broken")


def test_the_five_registries_share_the_rules():
    from kcpmpc.control import register_controller, unregister_controller
    from kcpmpc.control.qp import OSQPBackend, register_qp_solver, unregister_qp_solver
    from kcpmpc.prediction import ConstantVelocity, register_predictor, unregister_predictor

    for register, unregister, built_in in ((register_qp_solver, unregister_qp_solver, "osqp"),
                                           (register_predictor, unregister_predictor, "cv")):
        with pytest.raises(ValueError, match="already registered"):
            register(built_in, type("Other", (), {}))
    register_qp_solver("mine_too", OSQPBackend)
    register_predictor("mine_too", ConstantVelocity)
    register_controller("mine_too", lambda scenario, model, **kw: None, needs_model=False)
    with pytest.raises(ValueError, match="already registered"):
        register_controller("mine_too", lambda scenario, model, **kw: None)
    unregister_qp_solver("mine_too")
    unregister_predictor("mine_too")
    unregister_controller("mine_too")
