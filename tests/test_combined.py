"""Controllers side by side in one rollout (maic_jax.controllers.combined), and how the
reproduction compiles its rollouts (compiler options, one compile per program)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers as registry
from maic_jax import scenarios as scen
from maic_jax.controllers import combined
from maic_jax.reproduce import run
from maic_jax.reproduce.draws import DrawRanges

#: (controllers, experiments): IC has no belief (no readout), MAIC-GP has the end-effector
#: sense and reports mu_q and ee, MAIC-VAE's ablation reads the MVAE and logs its latent; the
#: inertial group passes a model per arm (the bottle)
CASES = {
    "vanilla": (("ic", "maic-gp"), ("vanilla", "noisy")),
    "inertial": (("ic", "maic-vae-ablated"), ("inertial",)),
}


@pytest.fixture(scope="module", params=list(CASES))
def alone_and_side_by_side(request):
    names, experiments = CASES[request.param]
    ctrls = [registry.get(n) for n in names]
    params = [run.controller_params(n) for n in names]
    scs = [scen.get(e) for e in experiments]
    kw = dict(n_arms=2, seed=0, duration_s=0.2, ranges=DrawRanges())
    both = run.run_group(ctrls, params, scs, **kw)
    # the last controller alone: its arms are the batch's last block, so a slice out of
    # place (controller-major, then experiment-major) shows there; the first block's
    # offset is 0 (one compile less each case)
    alone = run.run_group(ctrls[-1:], params[-1:], scs, **kw)
    return names, experiments, alone, both


def test_side_by_side_equals_alone(alone_and_side_by_side):
    names, experiments, alone, both = alone_and_side_by_side
    assert set(both) == {(c, e) for c in names for e in experiments}
    assert set(alone) == {(names[-1], e) for e in experiments}
    for key, a in alone.items():
        b = both[key]
        assert set(b.arms) == set(a.arms), key
        for name, x in a.arms.items():
            np.testing.assert_allclose(b.arms[name], x, rtol=1e-9, atol=1e-12, err_msg=str(key))
        for name, x in a.curve.items():
            np.testing.assert_allclose(b.curve[name], x, rtol=1e-9, atol=1e-12)
        for name, x in a.draws.items():
            np.testing.assert_array_equal(b.draws[name], x)
        assert b.rollout == names and a.rollout == (key[0],)
    # IC reports no belief: its perception error stays unmeasured, as alone
    e = experiments[0]
    assert np.isnan(both[("ic", e)].arms["perception_rmse_full"]).all()
    assert np.isfinite(both[(names[1], e)].arms["perception_rmse_full"]).all()


def test_combine_refuses_slow_or_camera_controllers():
    assert combined.can_combine(registry.get("aic"))
    assert combined.can_combine(registry.get("maic-vae-ablated"))  # no camera, one rate
    for name in ("mpc", "maic-vae"):
        assert not combined.can_combine(registry.get(name))
        with pytest.raises(ValueError, match=name):
            combined.combine([registry.get("aic"), registry.get(name)])
    pair = [registry.get("aic"), registry.get("ic")]
    assert combined.combine(pair) is combined.combine(pair)  # compiled runners are reused
    index, sub = combined.combined_params([c.default_params() for c in pair], [3, 1])
    assert index.tolist() == [0, 0, 0, 1] and len(sub) == 2
    with pytest.raises(ValueError, match="counts"):
        combined.combined_params([c.default_params() for c in pair], [1, 2, 3])


def test_compiler_options_by_policy(monkeypatch):
    aic, vae = registry.get("aic"), registry.get("maic-vae")
    assert run.compiler_options(aic) == {}  # the CPU has no autotuners
    with pytest.raises(ValueError, match="autotune"):
        run.compiler_options(aic, "sometimes")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    off = {"xla_gpu_autotune_level": 0}
    assert run.compiler_options(aic) == off and run.compiler_options(vae) == {}
    assert run.compiler_options(vae, "off") == off and run.compiler_options(aic, "on") == {}


def test_compile_once_compiles_a_program_once():
    once = run.CompileOnce()
    x = jnp.arange(4.0)
    first = once(jax.jit(lambda v: v * 2).lower(x), {})
    again = once(jax.jit(lambda v: v * 2).lower(x), {})  # another function, the same program
    other = once(jax.jit(lambda v: v * 3).lower(x), {})
    assert again is first and other is not first
    assert np.allclose(first(x), 2 * x) and np.allclose(other(x), 3 * x)


def test_plan_jobs_combines_only_what_can_share_a_rollout():
    pending = [(c, e) for c in ("aic", "mpc", "ic") for e in ("vanilla", "inertial", "noisy")]
    pending.append(("uaic", "inertial"))  # another group of pending experiments
    params = {c: c for c, _ in pending}

    def plan(combine):
        jobs = run.plan_jobs(pending, quick=True, params=params, combine=combine)
        return [([c.name for c in cs], ps, [sc.name for sc in g]) for cs, ps, g in jobs]

    assert plan(True) == [
        (["aic", "ic"], ["aic", "ic"], ["vanilla", "noisy"]),
        (["aic", "ic", "uaic"], ["aic", "ic", "uaic"], ["inertial"]),
        (["mpc"], ["mpc"], ["vanilla", "noisy"]),
        (["mpc"], ["mpc"], ["inertial"]),
    ]
    assert len(plan(False)) == 7 and all(len(cs) == 1 for cs, _, _ in plan(False))


def test_gpu_configuration_names_the_combined_controllers(monkeypatch):
    """On an accelerator the cells' rounding depends on which controllers share a rollout,
    so a run's configuration (its hash) names them; the CPU's configuration has neither."""
    kw = dict(n_arms=2, seed=0, quick=True, duration_s=None, ranges=DrawRanges())
    assert "combined" not in run.run_config(**kw) and "combine" not in run.run_config(**kw)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    on, off = run.run_config(**kw, combine=True), run.run_config(**kw, combine=False)
    assert "combined" not in off and off["combine"] is False
    assert "maic-vae-ablated" in on["combined"] and "aic" in on["combined"]
    assert not {"maic-vae", "mpc"} & set(on["combined"])
    assert run.config_hash(on) != run.config_hash(off)


def test_a_cell_is_resumed_only_from_the_rollout_it_would_run_in():
    """Side by side, which controllers share a rollout sets a cell's float32 rounding: a
    cell made alone, or among other controllers, is made again; a cell file older than the
    ``rollout`` field is kept."""

    def cell(c, e, rollout):
        return run.Cell(c, e, {}, {}, {}, (e,), {}, rollout)

    params = {c: c for c in ("ic", "aic", "mpc")}
    done = {
        ("ic", "vanilla"): cell("ic", "vanilla", ("ic", "aic")),
        ("aic", "vanilla"): cell("aic", "vanilla", ("aic",)),  # alone: another rollout
        ("ic", "inertial"): cell("ic", "inertial", ()),  # predates the field
        ("mpc", "vanilla"): cell("mpc", "vanilla", ("mpc",)),
    }
    kept = run.resumable(done, ["vanilla", "inertial"], quick=True, params=params, combine=True)
    assert sorted(kept) == [("ic", "inertial"), ("ic", "vanilla"), ("mpc", "vanilla")]
    alone = run.resumable(done, ["vanilla", "inertial"], quick=True, params=params, combine=False)
    assert sorted(alone) == [("aic", "vanilla"), ("ic", "inertial"), ("mpc", "vanilla")]
