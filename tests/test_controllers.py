"""Controllers as factories: the registry maps names to ``controller(preset, **overrides)``
factories, each Controller carries its own validation, senses, rates and free-energy model,
and one shared ``check_fields`` states every controller's parameter rules."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers, panda
from maic_jax import free_energy as fe
from maic_jax.controllers import aic, impedance, maic_gp, maic_vae, mpaif, mpc, uaic
from maic_jax.controllers.validation import JOINT_SHAPES, check_fields
from maic_jax.types import Controller, Goal, Obs

MODULES = [impedance, aic, uaic, maic_gp, maic_vae, mpc]
EXPECTED = {
    "ic": ((), 0, False),
    "aic": ((), 0, True),
    "uaic": ((), 0, True),
    "maic-gp": (("ee",), 0, True),
    "maic-gp-ablated": (("ee",), 0, True),
    "maic-vae": (("image",), maic_vae.SLOW_EVERY, False),
    "maic-vae-ablated": ((), 0, False),
    "mpc": ((), mpc.SLOW_EVERY, False),
    "aic-learned": ((), 0, True),
    "uaic-learned": ((), 0, True),
    "maic-gp-learned": (("ee",), 0, True),
    "mpaif": ((), mpaif.SLOW_EVERY, True),
    "mpaif-gp": (("ee",), mpaif.SLOW_EVERY, True),
}


def test_registry_names():
    assert controllers.names() == list(EXPECTED)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_every_factory_gives_a_stable_controller_with_valid_defaults(name):
    ctrl = controllers.get(name)
    assert isinstance(ctrl, Controller) and ctrl.name == name
    senses, slow_every, has_model = EXPECTED[name]
    assert ctrl.senses == senses and ctrl.slow_every == slow_every
    assert (ctrl.free_energy_model is not None) == has_model
    assert (ctrl.slow_step is not None) == (slow_every > 0)
    # equal requests give equal (hashable) Controllers: runner caches key on them
    again = controllers.get(name)
    assert again == ctrl and hash(again) == hash(ctrl) and {ctrl: 1}[again] == 1
    assert again.default_params is ctrl.default_params
    assert controllers.REGISTRY[name]() == ctrl
    p = ctrl.default_params()
    assert ctrl.validate(p) is p


def test_defaults_are_the_module_functions():
    assert controllers.get("aic").default_params is aic.default_params
    assert controllers.get("maic-gp-ablated").default_params is maic_gp.ablated_params
    assert controllers.get("maic-vae-ablated").default_params is maic_vae.ablated_params
    ctrl = controllers.get("uaic")
    assert ctrl.step is uaic.step and ctrl.validate is uaic.validate_params


def test_unknown_name_lists_the_choices():
    with pytest.raises(ValueError, match="unknown controller 'nope'; choose from ic, aic"):
        controllers.get("nope")


@pytest.mark.parametrize("mod", MODULES, ids=lambda m: m.__name__.rsplit(".", 1)[-1])
def test_unknown_preset_or_override_is_a_clear_error(mod):
    with pytest.raises(ValueError, match=r"unknown preset 'nope'; choose from ") as e:
        mod.controller(preset="nope")
    for preset in mod.PRESETS:
        assert preset in str(e.value)
    with pytest.raises(ValueError, match=r"unknown parameters \['k_nope'\]; fields: "):
        mod.controller(k_nope=1.0)
    assert mod.controller() is mod.controller(preset=mod.DEFAULT_PRESET)


def test_presets_and_overrides():
    assert float(aic.controller(preset="maic").default_params().k_a) == 9.0
    slow = aic.controller(k_a=20.0)
    assert slow == aic.controller(k_a=20.0) and slow != aic.controller()
    assert slow != aic.controller(k_a=20)  # an int gives an integer array: another entry
    assert float(slow.default_params().k_a) == 20.0 and slow.name == "aic"
    # unhashable overrides still work (a fresh Controller each call)
    per_joint = aic.controller(k_a=np.full(7, 30.0))
    np.testing.assert_array_equal(per_joint.default_params().k_a, np.full(7, 30.0))
    # values are validated when the params are made
    with pytest.raises(ValueError, match="aic: parameter k_a must be > 0"):
        aic.controller(k_a=-1.0).default_params()
    p = uaic.controller(preset="baioumy-later").default_params()
    np.testing.assert_array_equal(p.kp, uaic.PRESETS["baioumy-later"]["kp"])
    assert float(impedance.controller(ref_omega=8.0).default_params().ref_omega) == 8.0
    m = mpc.controller(horizon=5, n_iter=2).default_params()
    assert (m.horizon, m.n_iter) == (5, 2)
    assert mpc.controller(horizon=5, n_iter=2) == mpc.controller(n_iter=2, horizon=5)


def test_ablations_are_presets():
    abl = maic_gp.controller(preset="ablated")
    assert abl is controllers.get("maic-gp-ablated") and abl.senses == ("ee",)
    assert maic_gp.PRESETS["ablated"] == {**maic_gp.PRESETS["maic-code"], "use_ee": 0.0}
    vae = maic_vae.controller(preset="ablated")
    assert vae.name == "maic-vae-ablated" and vae.senses == ()
    # no frame, so no slow step: one rate, like the other controllers without a camera
    assert vae.slow_step is None and vae.slow_every == 0
    assert maic_vae.controller().slow_step is maic_vae.slow_step


def test_register_takes_a_factory(monkeypatch):
    monkeypatch.setattr(controllers, "REGISTRY", dict(controllers.REGISTRY))
    controllers.register("aic-slow", functools.partial(aic.controller, k_a=20.0))
    ctrl = controllers.get("aic-slow")
    assert ctrl.name == "aic-slow" and ctrl == controllers.get("aic-slow")
    assert float(ctrl.default_params().k_a) == 20.0
    assert "aic-slow" in controllers.names()


def test_old_register_form_is_refused_naming_the_new_one(monkeypatch):
    monkeypatch.setattr(controllers, "REGISTRY", dict(controllers.REGISTRY))
    for args in (
        ("mine", "maic_jax.controllers.aic", "default_params"),
        ("mine", "maic_jax.controllers.aic"),
    ):
        with pytest.raises(TypeError, match=r"register\(name, factory\)"):
            controllers.register(*args)
    assert "mine" not in controllers.names()


def test_free_energy_models():
    p = aic.default_params()
    q = jnp.asarray(panda.HOME)
    obs, goal = Obs(q=q + 0.01, dq=jnp.full(7, 0.02)), Goal(q=jnp.asarray(panda.GOALS[0]))
    x = {"q": obs.q, "dq": obs.dq}
    s = aic.init(p, Obs(q=q, dq=jnp.zeros(7)))
    mods, priors = controllers.get("aic").free_energy_model(p, s)
    want = fe.free_energy(s.mu, x, goal, *aic.model(p))
    assert float(fe.free_energy(s.mu, x, goal, mods, priors)) == pytest.approx(float(want))
    # the uAIC's prior is the prediction from state.mu_prev: the model reads the state
    pu = uaic.default_params()
    su = uaic.init(pu, Obs(q=q, dq=jnp.zeros(7)))
    moved = su._replace(mu_prev=su.mu_prev + 0.1)
    fem = controllers.get("uaic").free_energy_model
    f0 = fe.free_energy(su.mu, x, goal, *fem(pu, su))
    f1 = fe.free_energy(su.mu, x, goal, *fem(pu, moved))
    assert float(f1) != pytest.approx(float(f0))
    assert float(f1) == pytest.approx(
        float(fe.free_energy(su.mu, x, goal, *uaic.model(pu, moved.mu_prev)))
    )


# ----------------------------------------------------------------------------- check_fields
class _P:
    _fields = ("a", "b")

    def __init__(self, a, b):
        self.a, self.b = a, b


@pytest.mark.parametrize(
    "a, b, kw, match",
    [
        (
            np.ones(3),
            1.0,
            dict(shapes=JOINT_SHAPES),
            r"x: parameter a must be a scalar or a \(7,\)",
        ),
        (np.nan, 1.0, {}, "x: parameter a must be finite"),
        (0.0, 1.0, dict(positive=("a",)), r"x: parameter a must be > 0, got 0.0"),
        (1.0, -1.0, dict(nonnegative=("b",)), "x: parameter b must be >= 0"),
        (1.0, 2.0, dict(within={"b": (0, 1)}), r"x: parameter b must lie in \[0, 1\]"),
        (1.0, 0.5, dict(choices={"b": (0, 1)}), "x: parameter b must be 0 or 1"),
        (
            np.ones(6),
            1.0,
            dict(shapes={"a": ((..., 7),)}),
            r"a must be an array of shape \(\.\.\., 7\)",
        ),
    ],
)
def test_check_fields_rules_and_messages(a, b, kw, match):
    with pytest.raises(ValueError, match=match):
        check_fields("x", _P(a, b), **kw)


def test_check_fields_accepts_good_values_and_skips_unlisted_fields():
    check_fields("x", _P(np.ones(7), 0.0), positive=("a",), nonnegative=("b",), shapes=JOINT_SHAPES)
    check_fields("x", _P(np.ones((4, 7)), 1.0), shapes={"a": ((..., 7),)})
    check_fields("x", _P(1.0, "not a number"), fields=("a",))  # b is not checked


@pytest.mark.parametrize(
    "ctrl, field",
    [("ic", "K"), ("aic", "k_a"), ("uaic", "k_mu"), ("mpc", "h")],
)
def test_every_controller_states_its_rules_through_check_fields(ctrl, field):
    c = controllers.get(ctrl)
    p = c.default_params()
    bad = p._replace(**{field: 0.0}) if hasattr(p, "_replace") else p.replace(**{field: 0.0})
    with pytest.raises(ValueError, match=f"^{ctrl}: parameter {field} must be > 0"):
        c.validate(bad)
