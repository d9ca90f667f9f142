"""Controllers side by side in one rollout (maic_jax.controllers.combined), and how the
reproduction compiles its rollouts (compiler options, one compile per program)."""

from __future__ import annotations

import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers as registry
from maic_jax import kinematics
from maic_jax import scenarios as scen
from maic_jax.controllers import combined
from maic_jax.reproduce import run
from maic_jax.reproduce.draws import DrawRanges
from maic_jax.types import Goal, Obs

#: (controllers, experiments): IC and the MPC have no belief (no readout), the MPC has a slow
#: step (its plan, every 100 ticks), AIC reports its belief; the inertial group passes a
#: model per arm (the bottle). The end-effector sense and a readout of several keys (MAIC-GP)
#: are in test_with_counts_each_controller_steps_on_its_own_arms.
CASES = {
    "vanilla": (("ic", "mpc"), ("vanilla", "noisy")),
    "inertial": (("ic", "aic"), ("inertial",)),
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
    # IC and the MPC report no belief: their perception error stays unmeasured, as alone
    e = experiments[0]
    for name in names:
        measured = np.isfinite(both[(name, e)].arms["perception_rmse_full"])
        assert not measured.any() if name in ("ic", "mpc") else measured.all(), name


def test_combine_refuses_the_camera_and_mixed_slow_periods():
    assert combined.can_combine(registry.get("aic"))
    assert combined.can_combine(registry.get("maic-vae-ablated"))  # no camera, one rate
    assert combined.can_combine(registry.get("mpc"))  # a slow step, no camera
    assert not combined.can_combine(registry.get("maic-vae"))
    with pytest.raises(ValueError, match="maic-vae"):
        combined.combine([registry.get("aic"), registry.get("maic-vae")])
    mpc, mpaif = registry.get("mpc"), registry.get("mpaif")
    assert mpc.slow_every != mpaif.slow_every
    with pytest.raises(ValueError, match="periods"):
        combined.combine([mpc, mpaif])
    both = combined.combine([registry.get("aic"), mpc])
    assert both.slow_every == mpc.slow_every and both.slow_step is not None
    pair = [registry.get("aic"), registry.get("ic")]
    assert combined.combine(pair).slow_step is None and combined.combine(pair).slow_every == 0
    assert combined.combine(pair) is combined.combine(pair)  # compiled runners are reused
    index, sub = combined.combined_params([c.default_params() for c in pair], [3, 1])
    assert index.tolist() == [0, 0, 0, 1] and len(sub) == 2
    with pytest.raises(ValueError, match="counts"):
        combined.combined_params([c.default_params() for c in pair], [1, 2, 3])


def test_with_counts_each_controller_steps_on_its_own_arms():
    """With the arms' layout (counts), under a vmap of their number each controller computes
    on its own arms only: the same torques and readouts as every controller on every arm,
    and the states it keeps for the arms it does not drive are left as they were."""
    ctrls = [registry.get("aic"), registry.get("maic-gp")]
    params = [c.default_params() for c in ctrls]
    counts = [2, 3]
    every, sliced = combined.combine(ctrls), combined.combine(ctrls, counts)
    assert sliced is not every and sliced is combined.combine(ctrls, counts)
    p = combined.combined_params(params, counts)
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(0.0, 0.3, (5, 7)))
    dq = jnp.asarray(rng.normal(0.0, 0.1, (5, 7)))
    obs = Obs(q=q, dq=dq, ee=jax.vmap(kinematics.flange_position)(q))
    goal = Goal(q=jnp.zeros(7), ee=kinematics.flange_position(jnp.zeros(7)))
    axes = (combined.PARAMS_IN_AXES, 0, 0, None)
    out = {}
    for name, c in (("every", every), ("sliced", sliced)):
        s0 = jax.vmap(c.init, in_axes=(combined.PARAMS_IN_AXES, 0))(p, obs)
        s1, tau = jax.jit(jax.vmap(c.step, in_axes=axes))(p, s0, obs, goal)
        ro = jax.vmap(c.readout, in_axes=(combined.PARAMS_IN_AXES, 0, 0))(p, s1, obs)
        out[name] = (s0, s1, tau, ro)
    (_, e1, e_tau, e_ro), (s0, s1, tau, ro) = out["every"], out["sliced"]
    np.testing.assert_allclose(tau, e_tau, rtol=1e-12, atol=1e-12)
    assert set(ro) == set(e_ro)
    for key in ro:
        np.testing.assert_allclose(ro[key], e_ro[key], rtol=1e-12, atol=1e-12)
    own = [slice(0, 2), slice(2, 5)]
    other = [slice(2, 5), slice(0, 2)]
    for k in range(2):
        for a, b, e in zip(
            jax.tree.leaves(s0[k]), jax.tree.leaves(s1[k]), jax.tree.leaves(e1[k]), strict=True
        ):
            np.testing.assert_allclose(b[own[k]], e[own[k]], rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(b[other[k]], a[other[k]])  # not stepped
    # MAIC-GP's belief moved on arms it does not drive when every controller steps everywhere
    mu = lambda st: jax.tree.leaves(st[1])[0]  # noqa: E731
    assert not np.array_equal(mu(e1)[0:2], mu(out["every"][0])[0:2])
    # a vmap of another size (an arm chunk) falls back to every controller on every arm
    half = jax.tree.map(lambda x: x[:4], (p[0], s0, obs))
    sub = (half[0], p[1])
    t4 = jax.vmap(sliced.step, in_axes=axes)(sub, half[1], half[2], goal)[1]
    np.testing.assert_allclose(t4, e_tau[:4], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="counts"):
        combined.combine(ctrls, [0, 1])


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


def test_in_turn_serves_its_callers_in_the_order_they_asked():
    turn, entered, threads = run.InTurn(), [], []

    def waiter(name):
        with turn:
            entered.append(name)

    with turn:  # held while the others queue up, one after another
        for name in "cab":
            threads.append(threading.Thread(target=waiter, args=(name,)))
            threads[-1].start()
            deadline = time.monotonic() + 10  # until this one has asked
            while turn._issued < len(threads) + 1 and time.monotonic() < deadline:
                time.sleep(0.001)
        assert entered == []
    for t in threads:
        t.join(timeout=10)
    assert entered == ["c", "a", "b"]


def test_plan_jobs_combines_only_what_can_share_a_rollout():
    pending = [(c, e) for c in ("aic", "maic-vae", "ic") for e in ("vanilla", "inertial", "noisy")]
    pending.append(("uaic", "inertial"))  # another group of pending experiments
    params = {c: c for c, _ in pending}

    def plan(combine):
        jobs = run.plan_jobs(pending, quick=True, params=params, combine=combine)
        return [([c.name for c in cs], ps, [sc.name for sc in g]) for cs, ps, g in jobs]

    assert plan(True) == [
        (["aic", "ic"], ["aic", "ic"], ["vanilla", "noisy"]),
        (["aic", "ic", "uaic"], ["aic", "ic", "uaic"], ["inertial"]),
        (["maic-vae"], ["maic-vae"], ["vanilla", "noisy"]),
        (["maic-vae"], ["maic-vae"], ["inertial"]),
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
    assert "mpc" in on["combined"] and "maic-vae" not in on["combined"]
    assert run.config_hash(on) != run.config_hash(off)


def test_a_cell_is_resumed_only_from_the_rollout_it_would_run_in():
    """Side by side, which controllers share a rollout sets a cell's float32 rounding: a
    cell made alone, or among other controllers, is made again; a cell file older than the
    ``rollout`` field is kept."""

    def cell(c, e, rollout):
        return run.Cell(c, e, {}, {}, {}, (e,), {}, rollout)

    params = {c: c for c in ("ic", "aic", "maic-vae")}
    done = {
        ("ic", "vanilla"): cell("ic", "vanilla", ("ic", "aic")),
        ("aic", "vanilla"): cell("aic", "vanilla", ("aic",)),  # alone: another rollout
        ("ic", "inertial"): cell("ic", "inertial", ()),  # predates the field
        ("maic-vae", "vanilla"): cell("maic-vae", "vanilla", ("maic-vae",)),
    }
    kept = run.resumable(done, ["vanilla", "inertial"], quick=True, params=params, combine=True)
    assert sorted(kept) == [("ic", "inertial"), ("ic", "vanilla"), ("maic-vae", "vanilla")]
    alone = run.resumable(done, ["vanilla", "inertial"], quick=True, params=params, combine=False)
    assert sorted(alone) == [("aic", "vanilla"), ("ic", "inertial"), ("maic-vae", "vanilla")]


def test_run_gate_holds_runs_until_each_holder_has_released_it():
    gate, passed = run.RunGate([1, 2]), []
    waiter = threading.Thread(target=lambda: (gate.wait(), passed.append(True)))
    waiter.start()
    gate.release(1)
    gate.release(1)  # twice: still held by 2
    gate.release(7)  # a key that holds nothing
    waiter.join(timeout=0.2)
    assert passed == []
    gate.release(2)
    waiter.join(timeout=10)
    assert passed == [True]
    run.RunGate().wait()  # no holders: open at once


@pytest.mark.parametrize("backend", ["gpu", "cpu"])
def test_on_a_gpu_autotuned_rollouts_build_first_and_hold_the_runs(monkeypatch, backend):
    """_run_cells' schedule with the rollouts themselves replaced by a recorder: on a GPU
    MAIC-VAE's rollouts (compiled with the autotuners) build first, the bottle's group
    first, and no rollout runs before both have compiled; on the CPU nothing waits."""
    events, lock = [], threading.Lock()

    def note(*what):
        with lock:
            events.append(what)

    def fake_run_group(ctrls, ps, group, *, turns, **kw):
        names = "+".join(c.name for c in ctrls)
        where = "inertial" if group[0].bottle is not None else "4exp"
        with turns.build_lock:
            note("build", names, where)
            time.sleep(0.02)
        time.sleep(0.5 if "maic-vae" in names else 0.01)  # the autotuned compile is slower
        note("compiled", names, where)
        turns.gate.release(turns.key)
        turns.gate.wait()
        note("run", names, where)
        return {}

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    monkeypatch.setattr(run, "run_group", fake_run_group)
    names = ["ic", "aic", "maic-vae"]
    exps = ["vanilla", "inertial", "human"]
    run._run_cells(
        [(c, e) for c in names for e in exps], quick=True, n_arms=1, seed=0, duration_s=None,
        ranges=None, workers=4, params={n: None for n in names}, on_cells=lambda *a: None,
        combine=True,
    )  # fmt: skip
    builds = [e[1:] for e in events if e[0] == "build"]
    vae_compiled = max(i for i, e in enumerate(events) if e[:2] == ("compiled", "maic-vae"))
    first_run = min(i for i, e in enumerate(events) if e[0] == "run")
    if backend == "gpu":
        assert builds[:2] == [("maic-vae", "inertial"), ("maic-vae", "4exp")]
        assert first_run > vae_compiled
    else:  # longest first: the camera's rollouts, then the larger groups; no gate
        assert builds[0] == ("maic-vae", "4exp")
        assert first_run < vae_compiled
