"""Precisions learned on Monte Carlo draws of all five experiments, judged on held-out seeds.

    python sweeps/learn_precisions.py --size cpu --docs docs     # ~26 min on a 2-core CPU
    python sweeps/learn_precisions.py --size gpu --docs docs --time-limit 480   # one GPU
    bash bench/gpu_suite.sh OUT learned_precisions    # the same on the device, resumable

For each of AIC, uAIC and MAIC-GP (``--controllers``):

1. fit: the log-variances and rates (:data:`LEARNED`) by Adam with back-off on the
   multi-experiment loss ``L = mean_{e,p} log m_{e,p}`` (five experiments x transient,
   steady; :mod:`maic_jax.sweep.learned_precisions` says why), each step on a fresh
   Monte Carlo draw (training seeds ``--train-seed + i``, arms ``1..--train-arms``);
2. search: ``--steps + 1`` Sobol points of the same box on one draw (seed ``--search-seed``)
   of as many arms: the same number of closed-loop runs as the fit; its best point by L,
   and the transient-versus-steady Pareto front;
3. judge: hand-tuned (the default preset), gradient-learned, Sobol-best, online descent of F
   (:func:`~maic_jax.controllers.online_precision.online_precisions` from the hand-tuned
   values, variances bounded to ``--bounds``) and, for MAIC-GP, the learned set without
   the end-effector sense, on arms ``0..--test-arms - 1`` of the held-out seed ``--seed``
   (the cells of ``maic reproduce --seed K``), with the reproduction's bootstrap CIs.

Resumable: the fit's optimiser state is saved after every step (flax msgpack,
``OUT/<controller>/fit.msgpack``) and each finished stage as JSON; the same command goes on
where a killed or timed-out (``--time-limit``, exit status 75) run stopped. Outputs in
``--out``: ``results.json``, ``learned_precisions.md``, ``<controller>/learned_params.json``
(``maic run --params``), figures; ``--docs DIR`` also writes ``DIR/learned_precisions.md``
and its figures in ``DIR/img/``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import time
from pathlib import Path

import _script

#: the learned fields per controller: the variances and the rates
LEARNED: dict[str, tuple[str, ...]] = {
    "aic": ("var_q", "var_dq", "var_mu", "var_dmu", "k_mu", "k_a"),
    "uaic": ("var_q", "var_dq", "var_mu", "var_dmu", "k_mu"),
    "maic-gp": ("var_q", "var_dq", "var_mu", "var_dmu", "var_ee", "k_mu", "k_ee", "k_a"),
}

#: the sizes: a CPU demonstration and the GPU study
SIZES: dict[str, dict] = {
    "cpu": dict(protocol="short", steps=4, train_arms=2, test_arms=4, lr=0.2, chunk=16, window=500),
    # all four goals, held 2 s: 16 steps x 5 experiments x 16 arms, sized (by estimate, from
    # the per-tick latency of the GPU closed loop) for two device calls of 10 minutes,
    # resumed by --time-limit
    "gpu": dict(
        protocol="2:1:4", steps=16, train_arms=16, test_arms=64, lr=0.1, chunk=64, window=1000
    ),
}
EXIT_TIME_LIMIT = 75
SETS = ("hand-tuned", "learned", "sobol-best", "online-F")


def parse() -> argparse.ArgumentParser:
    ap = _script.parser(__doc__, "runs/learned_precisions", resumable=True)
    ap.add_argument("--size", choices=tuple(SIZES), default=None,
                    help="cpu or gpu (default: gpu on a GPU, else cpu)")  # fmt: skip
    ap.add_argument("--controllers", default="aic,uaic,maic-gp")
    ap.add_argument(
        "--protocol",
        default=None,
        help="full, quick, short or HOLD:TRANSIENT:GOALS (default: size's)",
    )
    ap.add_argument("--steps", type=int, default=None, help="Adam steps (default: size's)")
    ap.add_argument("--train-arms", type=int, default=None, help="arms per experiment per step")
    ap.add_argument("--test-arms", type=int, default=None, help="held-out arms per experiment")
    ap.add_argument("--lr", type=float, default=None, help="Adam step in log coordinates")
    ap.add_argument("--clip", type=float, default=1.0, help="global-norm gradient clip")
    ap.add_argument("--mode", default="forward", help="gradient mode: forward or reverse")
    ap.add_argument("--window", type=int, default=None, help="ticks per checkpointed window")
    ap.add_argument("--chunk", type=int, default=None, help="arms per experiment per eval call")
    ap.add_argument("--train-seed", type=int, default=1000, help="first training seed")
    ap.add_argument("--search-seed", type=int, default=900, help="the Sobol search's seed")
    ap.add_argument("--rate", type=float, default=0.2, help="online-F rate (1/s)")
    ap.add_argument("--bounds", default="0.1,100", help="online-F variance bounds LOW,HIGH")
    ap.add_argument("--time-limit", type=float, default=None,
                    help=f"seconds; stop after the step or stage that passes it (exit "
                         f"{EXIT_TIME_LIMIT}), the same command resumes")  # fmt: skip
    ap.add_argument("--workers", type=int, default=None,
                    help="controllers run side by side (default: all)")  # fmt: skip
    ap.add_argument("--docs", default=None, help="also write DIR/learned_precisions.md, DIR/img/")
    return ap


def main(argv=None) -> int:
    return _script.main(parse(), lambda a: run(a, argv), argv)


def _config(a: argparse.Namespace) -> dict:
    import jax

    from maic_jax.sweep import learned_precisions as lp

    size = a.size or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    c = dict(SIZES[size], size=size)
    if a.full:
        c["protocol"] = "full"
    for k in ("protocol", "steps", "train_arms", "test_arms", "lr", "window", "chunk"):
        v = getattr(a, k)
        if v is not None:
            c[k] = v
    if a.duration is not None:
        raise ValueError("--duration does not apply here: choose a --protocol")
    lp.protocol(c["protocol"])  # checked
    if c["steps"] < 0 or c["train_arms"] < 1 or c["test_arms"] < 1 or c["chunk"] < 1:
        raise ValueError("--steps must be >= 0; --train-arms, --test-arms, --chunk >= 1")
    if a.mode not in ("forward", "reverse"):
        raise ValueError(f"--mode must be forward or reverse, got {a.mode!r}")
    lo, hi = (float(x) for x in a.bounds.split(","))
    if not 0 < lo < hi:
        raise ValueError(f"--bounds must be 0 < LOW < HIGH, got {a.bounds}")
    train = set(range(a.train_seed, a.train_seed + c["steps"] + 1))
    if a.seed in train or a.search_seed in train or a.seed == a.search_seed:
        raise ValueError("the training, search and held-out (--seed) seeds must be disjoint")
    ctrls = [x for x in a.controllers.split(",") if x]
    for x in ctrls:
        if x not in LEARNED:
            raise ValueError(f"unknown controller {x!r}; choose from {', '.join(LEARNED)}")
    c |= dict(
        controllers=ctrls,
        clip=a.clip,
        mode=a.mode,
        train_seed=a.train_seed,
        search_seed=a.search_seed,
        test_seed=a.seed,
        rate=a.rate,
        bounds=[lo, hi],
        x64=bool(jax.config.jax_enable_x64),
        backend=jax.default_backend(),
    )
    return c


def _digest(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _stage(path: Path, digest: str, fresh: bool) -> dict | None:
    """A finished stage's document, when it exists with the same configuration digest."""
    if fresh or not path.exists():
        return None
    doc = json.loads(path.read_text())
    if doc.get("digest") != digest:
        raise ValueError(f"{path} is from another configuration: pass --fresh or another --out")
    return doc


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _script.write_json(path, doc)


def _command(argv) -> str:
    return " ".join(["python", "sweeps/learn_precisions.py", *map(shlex.quote, argv)])


class TimeUp(Exception):
    """The --time-limit passed: the state is saved, the same command resumes."""


def run(a: argparse.Namespace, argv=None) -> int:
    from maic_jax.reproduce import run as repro

    t_start = time.monotonic()
    deadline = None if a.time_limit is None else t_start + a.time_limit
    cfg = _config(a)
    if not a.no_plot:
        _script.pyplot()
    repro.enable_compilation_cache(True)
    out = Path(a.out or "runs/learned_precisions")
    out.mkdir(parents=True, exist_ok=True)
    argv = sys.argv[1:] if argv is None else list(argv)
    from concurrent.futures import ThreadPoolExecutor

    # one thread per controller: tracing holds the GIL, XLA's compiles and runs release it
    workers = a.workers or len(cfg["controllers"])
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futs = {
            n: pool.submit(_controller, n, cfg, out / n, a.fresh, deadline)
            for n in cfg["controllers"]
        }
        errors = {n: f.exception() for n, f in futs.items()}
    for e in errors.values():
        if e is not None and not isinstance(e, TimeUp):
            raise e
    stopped = [str(e) for e in errors.values() if isinstance(e, TimeUp)]
    if stopped:
        print(f"learn_precisions: time limit reached ({'; '.join(stopped)}); run the same "
              "command to resume", flush=True)  # fmt: skip
        return EXIT_TIME_LIMIT
    results = {n: f.result() for n, f in futs.items()}
    from maic_jax.sweep import learned_precisions as lp

    doc = dict(
        config=cfg,
        command=_command(argv),
        device=repro.device_description(),
        controllers=results,
    )
    doc["analysis"] = lp.analyse(results)
    _write(out / "results.json", doc)
    figs = [] if a.no_plot else _figures(doc, out / "img")
    md = _markdown(doc, [f"img/{f.name}" for f in figs])
    (out / "learned_precisions.md").write_text(md)
    if a.docs:
        import shutil

        d = Path(a.docs)
        (d / "img").mkdir(parents=True, exist_ok=True)
        for f in figs:
            shutil.copy(f, d / "img" / f.name)
        (d / "learned_precisions.md").write_text(md)
    print(md)
    return 0


def _check_time(deadline, what: str) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise TimeUp(f"before {what}")


def _controller(name: str, cfg: dict, out: Path, fresh: bool, deadline) -> dict:
    import jax.numpy as jnp
    import numpy as np

    from maic_jax import controllers as registry
    from maic_jax import search_space as ss
    from maic_jax import sweep
    from maic_jax.controllers.online_precision import online_precisions
    from maic_jax.sweep import learned_precisions as lp

    ctrl = registry.get(name)
    base = ctrl.validate(ctrl.default_params())
    space = tuple(d for d in ss.SPACES[name] if d.name in LEARNED[name])
    fields = [d.name for d in space]
    prot = lp.protocol(cfg["protocol"])
    groups = lp.make_groups(ctrl, prot)
    order = lp.experiment_order(groups)
    digest = _digest(dict(cfg, controller=name, space=[tuple(d) for d in space]))
    meta = dict(digest=digest)
    out.mkdir(parents=True, exist_ok=True)
    hand = np.array([float(np.mean(np.asarray(getattr(base, f)))) for f in fields])
    batched = fields + (["use_ee"] if "use_ee" in ss.fields(base) else [])

    # 1. fit
    fit_doc = _stage(out / "fit.json", digest, fresh)
    if fit_doc is None:
        ckpt = out / "fit.msgpack"
        if fresh and ckpt.exists():
            ckpt.unlink()
        _check_time(deadline, f"{name}: fit")
        loss_fn = lp.make_loss(ctrl, space, base, groups, window=cfg["window"], mode=cfg["mode"])

        def show(r):
            cells = np.sqrt(np.asarray(r.cells))
            print(
                f"{name} fit {r.it}/{cfg['steps']} seed {r.seed}: L {r.loss:.4f}"
                f"{' FAILED' if r.failed else ''} |g| {r.grad_norm:.3g}"
                f" transient {np.exp(np.mean(np.log(cells[:, 0]))):.4f}"
                f" steady {np.exp(np.mean(np.log(cells[:, 1]))):.4f} rad ({r.seconds:.1f} s)",
                flush=True,
            )

        res = lp.fit(
            loss_fn,
            space,
            hand,
            groups,
            steps=cfg["steps"],
            n_arms=cfg["train_arms"],
            train_seed=cfg["train_seed"],
            lr=cfg["lr"],
            clip=cfg["clip"],
            checkpoint=ckpt,
            meta=meta,
            deadline=deadline,
            callback=show,
        )
        if not res.done:
            raise TimeUp(f"{name}: fit at step {len(res.trace)} of {cfg['steps'] + 1}")
        fit_doc = dict(
            digest=digest,
            fields=fields,
            experiments=list(order),
            hand_tuned=hand.tolist(),
            learned=res.values.tolist(),
            trace=[r._asdict() for r in res.trace],
            seconds=sum(r.seconds for r in res.trace),
        )
        _write(out / "fit.json", fit_doc)
    learned = np.asarray(fit_doc["learned"])
    p_learned = ss.at(space, base, learned)
    sweep.save_params(
        out / "learned_params.json",
        name,
        p_learned,
        method="multi-experiment gradient fit (sweeps/learn_precisions.py)",
        digest=digest,
    )

    # 2. search
    search = _stage(out / "search.json", digest, fresh)
    if search is None:
        _check_time(deadline, f"{name}: search")
        t = time.perf_counter()
        pts = lp.sobol_values(space, cfg["steps"] + 1, seed=0)
        sets = {f"sobol-{i}": ss.at(space, base, v) for i, v in enumerate(pts)}
        sets |= {"hand-tuned": base, "learned": p_learned}
        draws = lp.draw_all(groups, cfg["search_seed"], cfg["train_arms"], first_arm=1)
        per, _ = lp.evaluate_sets(
            ctrl, groups, sets, draws, batched_fields=batched, chunk=cfg["chunk"]
        )
        rows = {}
        for lab in sets:
            cells, failed = lp.cells_mse(per[lab], order)
            rows[lab] = dict(
                cells=cells.tolist(),
                failed=failed,
                loss=None if failed else float(lp.combine(jnp.asarray(cells))),
            )
        ok = [i for i in range(len(pts)) if rows[f"sobol-{i}"]["loss"] is not None]
        best = min(ok, key=lambda i: rows[f"sobol-{i}"]["loss"]) if ok else None
        search = dict(
            digest=digest,
            points=pts.tolist(),
            rows=rows,
            best=best,
            n_failed=len(pts) - len(ok),
            seconds=time.perf_counter() - t,
        )
        _write(out / "search.json", search)
    best = search["best"]
    p_sobol = ss.at(space, base, np.asarray(search["points"][best])) if best is not None else base

    # 3. judge
    judge = _stage(out / "judge.json", digest, fresh)
    if judge is None:
        _check_time(deadline, f"{name}: judge")
        t = time.perf_counter()
        draws = lp.draw_all(groups, cfg["test_seed"], cfg["test_arms"], first_arm=0)
        sets = {"hand-tuned": base, "learned": p_learned, "sobol-best": p_sobol}
        if "use_ee" in ss.fields(base):
            sets["learned, no ee"] = p_learned._replace(use_ee=jnp.zeros_like(base.use_ee))
        per, _ = lp.evaluate_sets(
            ctrl, groups, sets, draws, batched_fields=batched, chunk=cfg["chunk"]
        )
        lo, hi = cfg["bounds"]
        online = online_precisions(ctrl, rate=cfg["rate"], bounds=(lo, hi))
        per_on, fin = lp.evaluate_sets(
            online, groups, {"online-F": base}, draws, batched_fields=batched,
            chunk=cfg["test_arms"],
        )  # fmt: skip
        per |= per_on
        final_vars = {
            e: {
                f: float(np.mean(np.exp(-np.asarray(fin["online-F"][e].log_prec[f]))))
                for f in fin["online-F"][e].log_prec
            }
            for e in order
        }
        judge = dict(
            digest=digest,
            per_arm={
                lab: {e: {k: np.asarray(v).tolist() for k, v in m.items()} for e, m in d.items()}
                for lab, d in per.items()
            },
            online_final_variances=final_vars,
            seconds=time.perf_counter() - t,
        )
        _write(out / "judge.json", judge)
    return dict(
        fields=fields,
        experiments=list(order),
        space=[dict(name=d.name, low=d.low, high=d.high) for d in space],
        hand_tuned=dict(zip(fields, fit_doc["hand_tuned"], strict=True)),
        learned=dict(zip(fields, fit_doc["learned"], strict=True)),
        sobol_best=dict(zip(fields, np.asarray(search["points"][best]).tolist(), strict=True))
        if best is not None
        else None,
        fit=fit_doc,
        search=search,
        judge=judge,
        seconds=dict(fit=fit_doc["seconds"], search=search["seconds"], judge=judge["seconds"]),
    )


# -- the report ---------------------------------------------------------------------------------

LABELS = {"hand-tuned": "hand-tuned", "learned": "learned", "sobol-best": "Sobol-best",
          "online-F": "online-F", "learned, no ee": "learned, no ee"}  # fmt: skip


def _ci(c: dict) -> str:
    if not c or c["n"] == 0:
        return "-"
    fail = f" ({c['n_failed']} failed)" if c["n_failed"] else ""
    return f"{c['mean']:.4f} [{c['lo']:.4f}, {c['hi']:.4f}]{fail}"


def _v(x: float) -> str:
    return f"{x:.4g}"


def _markdown(doc: dict, figs: list[str]) -> str:
    from maic_jax.sweep import learned_precisions as lp

    cfg, an, ctrls = doc["config"], doc["analysis"], doc["controllers"]
    prot = lp.protocol(cfg["protocol"])
    steps, A, N = cfg["steps"], cfg["train_arms"], cfg["test_arms"]
    precision = "float64" if cfg["x64"] else "float32"
    names = list(ctrls)
    L = []
    w = L.append
    w("# Learned precisions: fitted on Monte Carlo draws of five experiments, judged held-out\n")
    w(
        f"Generated by `{doc['command']}` on {doc['device']} ({precision}); every number below "
        "comes from that run (`results.json` in its output folder). Rerun the command to "
        "regenerate this page.\n"
    )
    secs = ", ".join(f"{n} {sum(ctrls[n]['seconds'].values()):.0f} s" for n in names)
    w(f"Compute time (fit + search + judgement, compilation included): {secs}.\n")
    w("## Protocol, seeds and sizes\n")
    hand_cells = (
        f"`maic reproduce --seed {cfg['test_seed']} --arms {N}"
        + (" --quick" if cfg["protocol"] == "quick" else "")
        + "`"
    )
    same = (
        f"the cells of {hand_cells}"
        if cfg["protocol"] in ("quick", "full")
        else "the reproduction's cells for this protocol"
    )
    w(
        f"- Protocol `{prot.name}`: the paper's first {prot.n_goals} goals, each held "
        f"{prot.hold_s:g} s (transient the first {prot.transient_s:g} s of each hold, steady "
        f"the rest), {prot.duration_s:g} s in all. The same protocol for the fit, the search "
        "and the judgement."
    )
    w(
        "- Disturbances: the reproduction's Monte Carlo draws "
        "(`maic_jax/reproduce/draws.py`: bottle and water mass and slosh, band stiffness and "
        "rest length, push time, link, direction, size and duration, noise stream)."
    )
    w(
        f"- Fit: {steps} Adam steps (lr {cfg['lr']:g} in log coordinates, global-norm clip "
        f"{cfg['clip']:g}, back-off to the last good point with half the step after a failed "
        f"arm), gradient by {cfg['mode']} mode through the closed loop; step i draws arms "
        f"1..{A} of every experiment from training seed {cfg['train_seed']} + i "
        f"(seeds {cfg['train_seed']}..{cfg['train_seed'] + steps}); learned = the last iterate "
        "with no failed arm."
    )
    w(
        f"- Search: {steps + 1} scrambled Sobol points of the same box, each on arms 1..{A} of "
        f"seed {cfg['search_seed']}: the fit's number of closed-loop runs "
        f"({(steps + 1) * A * 5}). Sobol-best = the lowest L."
    )
    w(
        f"- Held-out judgement: arms 0..{N - 1} of seed {cfg['test_seed']} ({same}; arm 0 "
        "the nominal experiment, which no training draw holds), mean and 95 % percentile "
        "bootstrap interval (`maic_jax.reproduce.statistics`, 2000 resamples) of the joint "
        "goal RMSE per arm; failed arms excluded and counted. In vanilla every arm is the "
        "same world (no noise, deterministic friction), so its interval has zero width."
    )
    lo, hi = cfg["bounds"]
    w(
        f"- Online-F: the controller descends F in its log-precisions while it runs (rate "
        f"{cfg['rate']:g} 1/s, every variance bounded to [{lo:g}, {hi:g}], inside the search "
        "box), starting from the hand-tuned values.\n"
    )
    w("## Loss\n")
    w(
        "With `MSE_{e,p,a}` the mean squared joint goal error of arm a of experiment e in "
        "phase p (per tick and joint, rad^2) and A arms per draw:\n"
    )
    w(
        "```\nm_{e,p} = 1/A sum_a MSE_{e,p,a}\n"
        "L       = 1/10 sum_{e in 5 experiments} sum_{p in (transient, steady)} log m_{e,p}\n```\n"
    )
    ratio = _phase_ratio(an, names)
    w(
        "L is the log of the geometric mean of the ten cells the reproduction reports. The "
        "logarithm makes every cell count by its relative change: here the hand-tuned "
        f"transient's mean squared error is {ratio:.0f} times the steady one (held-out, "
        "geometric mean over controllers and experiments), so in a plain sum of squared "
        "errors the transient would weigh that much more and a slightly better transient could "
        "buy a worse steady state; nor does the experiment with the largest errors outweigh "
        "the others.\n"
    )
    w("## Learned values\n")
    for n in names:
        c = ctrls[n]
        w(f"**{n}**\n")
        w("| field | box | hand-tuned | learned | Sobol-best |")
        w("|---|---|---|---|---|")
        sb = c["sobol_best"] or {}
        for d in c["space"]:
            f = d["name"]
            w(
                f"| `{f}` | {d['low']:g}-{d['high']:g} | {_v(c['hand_tuned'][f])} | "
                f"{_v(c['learned'][f])} | {_v(sb[f]) if f in sb else '-'} |"
            )
        tr = c["fit"]["trace"]
        nf = sum(r["failed"] for r in tr)
        w(
            f"\nFit: L {tr[0]['loss']:.4f} (start, seed {tr[0]['seed']}) -> {tr[-1]['loss']:.4f} "
            f"(step {tr[-1]['it']}, seed {tr[-1]['seed']}); {nf} of {len(tr)} iterates had a "
            f"failed arm. Search: {c['search']['n_failed']} of {steps + 1} Sobol points had a "
            "failed arm.\n"
        )
    if figs:
        w(f"![fit traces]({figs[0]})\n")
    w("## Held-out goal RMSE [rad], mean [95 % CI]\n")
    for n in names:
        cells = an["cells"][n]
        labs = [lab for lab in LABELS if lab in cells]
        w(
            f"**{n}** (verdict: learned against hand-tuned; *better* / *worse* when the "
            "intervals are separated)\n"
        )
        w(
            "| experiment | phase | " + " | ".join(LABELS[x] for x in labs) + " | learned vs "
            "hand-tuned |"
        )
        w("|---|---|" + "---|" * (len(labs) + 1))
        for e in [x for x in lp.EXPERIMENTS if x in ctrls[n]["experiments"]]:
            for p in lp.PHASES:
                row = " | ".join(_ci(cells[lab][e][p]) for lab in labs)
                w(f"| {e} | {p} | {row} | {an['verdicts'][n]['learned'][e][p]} |")
        w("")
    w("### Does the learned set beat the hand-tuned one?\n")
    w("| controller | set | better | worse | overlap | better in (experiment, phase) |")
    w("|---|---|---|---|---|---|")
    for n in names:
        for lab, per in an["verdicts"][n].items():
            cnt = {k: 0 for k in ("better", "worse", "overlap")}
            where = []
            for e, d in per.items():
                for p in ("transient", "steady"):
                    cnt[d[p]] = cnt.get(d[p], 0) + 1
                    if d[p] == "better":
                        where.append(f"{e} {p}")
            w(
                f"| {n} | {LABELS[lab]} | {cnt['better']} | {cnt['worse']} | {cnt['overlap']} | "
                f"{', '.join(where) or '-'} |"
            )
    w("\n(Counts over the 5 experiments x transient, steady.)\n")
    w("## Transient versus steady: the Pareto front\n")
    w(
        f"Every Sobol point, the hand-tuned and the learned set on the search draw (seed "
        f"{cfg['search_seed']}); each axis the geometric mean over the five experiments of the "
        "phase's root mean square goal error. A point is on the front when no other point has "
        "both errors lower or equal.\n"
    )
    if len(figs) > 1:
        w(f"![Pareto fronts]({figs[1]})\n")
    w("| controller | hand-tuned (transient, steady) | learned | on the front |")
    w("|---|---|---|---|")
    for n in names:
        pa = an["pareto"][n]
        ix = {lab: i for i, lab in enumerate(pa["labels"])}

        def pt(lab, pa=pa, ix=ix):
            i = ix[lab]
            return f"{pa['transient'][i]:.4f}, {pa['steady'][i]:.4f}"

        w(f"| {n} | {pt('hand-tuned')} | {pt('learned')} | {', '.join(pa['front'])} |")
    w("")
    w("## Can the end-effector sense make MAIC-GP beat AIC and uAIC?\n")
    w(
        "Held-out, per experiment and phase: each controller's best set (lowest mean among "
        "hand-tuned, learned, Sobol-best, online-F), and MAIC-GP's best against AIC's and "
        "uAIC's best (separated intervals).\n"
    )
    w("| experiment | phase | MAIC-GP best | AIC best | uAIC best | vs AIC | vs uAIC |")
    w("|---|---|---|---|---|---|---|")
    wins, beats = [], {"aic": [], "uaic": []}
    for e, per in an["best"].items():
        for p in lp.PHASES:
            b = per[p]
            v = an["versus"][e][p]

            def cell(c, b=b):
                return f"{_ci(b[c])} ({LABELS[b[c]['label']]})" if c in b else "-"

            va, vu = v.get("maic-gp vs aic", "-"), v.get("maic-gp vs uaic", "-")
            if va == "better" and vu == "better":
                wins.append(f"{e} {p}")
            for o, v_o in (("aic", va), ("uaic", vu)):
                if v_o == "better":
                    beats[o].append(f"{e} {p}")
            w(f"| {e} | {p} | {cell('maic-gp')} | {cell('aic')} | {cell('uaic')} | {va} | {vu} |")
    if an["best"]:
        w(
            "\n**Answer (held-out):** MAIC-GP beats both AIC and uAIC with separated intervals in "
            + (", ".join(wins) if wins else "no experiment and phase")
            + "; it beats AIC's best in "
            + (", ".join(beats["aic"]) or "none")
            + " and uAIC's best in "
            + (", ".join(beats["uaic"]) or "none")
            + ".\n"
        )
    if "maic-gp" in an["verdicts"] and "learned, no ee" in an["verdicts"]["maic-gp"]:
        w(
            "The sense itself, at the learned precisions: MAIC-GP's learned set with the sense "
            "against the same set with `use_ee = 0` (held-out); the verdict is the set without "
            "the sense against the set with it (*worse*: the sense lowers the error).\n"
        )
        w("| experiment | transient | steady |")
        w("|---|---|---|")
        c = an["cells"]["maic-gp"]
        for e in [x for x in lp.EXPERIMENTS if x in ctrls["maic-gp"]["experiments"]]:
            vs = {p: lp.compare(_stats(c["learned, no ee"][e][p]), _stats(c["learned"][e][p]))
                  for p in ("transient", "steady")}  # fmt: skip
            w(
                f"| {e} | {_ci(c['learned'][e]['transient'])} vs "
                f"{_ci(c['learned, no ee'][e]['transient'])}: no-ee {vs['transient']} | "
                f"{_ci(c['learned'][e]['steady'])} vs {_ci(c['learned, no ee'][e]['steady'])}: "
                f"no-ee {vs['steady']} |"
            )
        w("")
    w(
        "Under any precision setting of the search (the lowest root mean square error over the "
        f"arms of any of the {steps + 1} Sobol points, per cell, search draw; the same worlds "
        "for every controller):\n"
    )
    w("| experiment | phase | " + " | ".join(names) + " | lowest |")
    w("|---|---|" + "---|" * (len(names) + 1))
    for e in lp.EXPERIMENTS:
        for p in lp.FIT_PHASES:
            vals = {n: (an["oracle"][n].get(e) or {}).get(p) for n in names}
            got = {n: v["rmse"] for n, v in vals.items() if v}
            row = " | ".join(f"{got[n]:.4f}" if n in got else "-" for n in names)
            low = min(got, key=got.get) if got else "-"
            w(f"| {e} | {p} | {row} | {low} |")
    w("")
    w("## Online descent of F: variances at the end of the protocol\n")
    w("Mean over the held-out arms.\n")
    for n in names:
        fv = ctrls[n]["judge"]["online_final_variances"]
        fields = list(next(iter(fv.values())))
        w(
            f"**{n}** (hand-tuned: "
            + ", ".join(
                f"{f} {_v(ctrls[n]['hand_tuned'][f])}"
                for f in fields
                if f in ctrls[n]["hand_tuned"]
            )
            + ")\n"
        )
        w("| experiment | " + " | ".join(f"`{f}`" for f in fields) + " |")
        w("|---|" + "---|" * len(fields))
        for e, d in fv.items():
            w(f"| {e} | " + " | ".join(_v(d[f]) for f in fields) + " |")
        w("")
    w("## Presets\n")
    w(
        'The learned sets are the controllers\' `learned` presets (`make_params("learned")`, '
        '`controller(preset="learned")`), with this run as their provenance; the run also '
        "writes `<controller>/learned_params.json` for `maic run --params`.\n"
    )
    for n in names:
        vals = ", ".join(f"{f}={v:.6g}" for f, v in ctrls[n]["learned"].items())
        w(f"- `{n}`: {vals}")
    return "\n".join(L) + "\n"


def _phase_ratio(an: dict, names: list[str]) -> float:
    import numpy as np

    r = [
        (c["transient"]["mean"] / c["steady"]["mean"]) ** 2
        for n in names
        for c in an["cells"][n]["hand-tuned"].values()
        if c["steady"]["n"] and c["steady"]["mean"] > 0
    ]
    return float(np.exp(np.mean(np.log(r)))) if r else float("nan")


def _stats(d: dict):
    from maic_jax.reproduce.statistics import CellStats

    return CellStats(d["mean"], d["lo"], d["hi"], d["n"], d["n_failed"])


def _figures(doc: dict, folder: Path) -> list[Path]:
    import numpy as np
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    plt = _script.pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    ctrls, an = doc["controllers"], doc["analysis"]
    names = list(ctrls)
    out = []
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for n in names:
        tr = ctrls[n]["fit"]["trace"]
        it = np.array([r["it"] for r in tr])
        loss = np.array([r["loss"] for r in tr])
        bad = np.array([r["failed"] for r in tr])
        (line,) = ax.plot(it, loss, "o-", label=n, ms=3)
        ax.plot(it[bad], loss[bad], "x", color=line.get_color(), ms=8)
    ax.set_xlabel("step (a fresh training draw each)")
    ax.set_ylabel("L = mean log MSE [log rad^2]")
    ax.legend(fontsize=8)
    ax.set_title("fit on all five experiments (x: a failed arm)", fontsize=9)
    p = folder / "learned_precisions_fit.png"
    _script.save_figure(fig, p)
    out.append(p)
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.6), squeeze=False)
    for ax, n in zip(axes[0], names, strict=True):
        pa = an["pareto"][n]
        x, y = np.array(pa["transient"], float), np.array(pa["steady"], float)
        labs = pa["labels"]
        sob = np.array([lab.startswith("sobol-") for lab in labs])
        ax.scatter(x[sob], y[sob], s=12, c="0.6", label="Sobol points")
        fr = [labs.index(lab) for lab in pa["front"]]
        ax.plot(x[fr], y[fr], "-", c="k", lw=1, label="Pareto front")
        for lab, mk in (("hand-tuned", "s"), ("learned", "*")):
            i = labs.index(lab)
            ax.scatter([x[i]], [y[i]], marker=mk, s=80, label=lab, zorder=3)
        best = ctrls[n]["search"]["best"]
        if best is not None:
            i = labs.index(f"sobol-{best}")
            ax.scatter([x[i]], [y[i]], marker="D", s=40, label="Sobol-best", zorder=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # log ticks within one decade overlap
            axis.set_minor_formatter(NullFormatter())
            axis.set_major_formatter(FormatStrFormatter("%.3g"))
        ax.set_xlabel("transient RMSE, geometric mean [rad]")
        ax.set_ylabel("steady RMSE, geometric mean [rad]")
        ax.set_title(n, fontsize=9)
    axes[0][0].legend(fontsize=7)
    p = folder / "learned_precisions_pareto.png"
    _script.save_figure(fig, p)
    out.append(p)
    return out


if __name__ == "__main__":
    _script.run_script("learn_precisions", main)
