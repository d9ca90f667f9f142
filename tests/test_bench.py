"""The benchmarks' own helpers (the benchmarks themselves run in bench/, not here)."""

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import kernels_per_run


def _scan_hlo(n: int) -> str:
    def body(x, _):
        # a sort is never fused with its neighbours: at least one kernel per iteration
        return jnp.sort(jnp.sin(x) * 1.5 + x[::-1]), None

    f = jax.jit(lambda x: jax.lax.scan(body, x, None, length=n)[0])
    return f.lower(jnp.arange(16.0)).compile().as_text()


def _run_gpu_suite(tmp_path, part: str, *flags: str) -> dict:
    """Run ``bash bench/gpu_suite.sh OUT <part> <flags>`` on this machine (results in
    ``tmp_path/r``, ``XLA_FLAGS`` and the remat setting cleared); returns the JSON files packed
    into ``OUT/results.tgz``, by name. The suite makes the GPU figures on the device machine,
    where a broken script costs a device call."""
    import json
    import os
    import subprocess
    import sys
    import tarfile
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "BENCH_TMP": str(tmp_path / "r"),
    }
    env.pop("XLA_FLAGS", None)
    env.pop("JAX_COMPILER_ENABLE_REMAT_PASS", None)
    out = tmp_path / "out"
    subprocess.run(["bash", "bench/gpu_suite.sh", str(out), part, *flags], cwd=root, env=env,
                   check=True, capture_output=True, timeout=400)  # fmt: skip
    with tarfile.open(out / "results.tgz") as tar:
        return {
            Path(m.name).name: json.load(tar.extractfile(m))
            for m in tar.getmembers()
            if m.name.endswith(".json")
        }


def test_kernels_per_run_counts_a_loop_body_once_per_trip():
    a, b = kernels_per_run(_scan_hlo(7)), kernels_per_run(_scan_hlo(14))
    per_trip = (b - a) / 7
    assert per_trip >= 1 and per_trip == int(per_trip)
    assert a - 7 * per_trip >= 0  # what runs once, outside the loop


def test_the_readings_floor_runs_the_readings():
    # bench/closed_loop.py's floors: the noise draw must be part of the timed program (an
    # unused scan output is dropped by XLA, and the floor then measured nothing)
    import bench.closed_loop as closed_loop

    res = closed_loop.run(
        quick=True, controllers=("plant-step", "plant-step+readings"), batches=[2], steps=10
    )
    rows = {r["controller"]: r for r in res["throughput"]}
    assert not res["errors"] and set(rows) == {"plant-step", "plant-step+readings"}
    assert all(r["finite"] and r["n_steps"] == 10 for r in rows.values())
    assert rows["plant-step+readings"]["kernels_per_tick"] > rows["plant-step"]["kernels_per_tick"]
    assert all(r["device_bytes"] > 0 for r in rows.values())


def test_memory_footprint_counts_arguments_and_outputs():
    from bench.closed_loop import memory_footprint

    x = jnp.zeros((64, 100), jnp.float32)
    m = memory_footprint(jax.jit(lambda v: v * 2).lower(x).compile(), 64)
    assert m["device_bytes"] >= 2 * x.nbytes  # the argument and the (undonated) output
    assert m["bytes_per_arm"] == m["device_bytes"] / 64


def test_a_case_name_says_whether_the_model_is_folded_in():
    from bench.closed_loop import _split_model_suffix

    assert _split_model_suffix("aic+model-arg") == ("aic", False)
    assert _split_model_suffix("maic-gp+model-folded") == ("maic-gp", True)
    assert _split_model_suffix("plant-step+readings") == ("plant-step+readings", None)


def test_parallel_compiles_hand_each_case_over_as_soon_as_it_is_compiled(monkeypatch):
    # a GPU host compiles every case in threads; a slow compile (a program past the memory
    # limit) must not hold up a case whose compile has ended
    import os
    import threading

    import bench.closed_loop as closed_loop

    monkeypatch.setattr(os, "cpu_count", lambda: 16)  # a GPU host's cores: several workers

    release = threading.Event()

    class Lowered:
        def __init__(self, name, wait):
            self.name, self.wait = name, wait

        def compile(self):
            if self.wait:
                assert release.wait(30), "the slow compile was never released"
            if self.name == "bad":
                raise MemoryError("out of memory")
            return self.name

    lowered = {"slow": Lowered("slow", True), "fast": Lowered("fast", False)}
    turns = closed_loop._compiled_in_turn(lowered, gpu=True)
    case, (comp, _) = next(turns)  # returns while "slow" is still compiling
    assert (case, comp) == ("fast", "fast")
    release.set()
    assert [(c, r[0]) for c, r in turns] == [("slow", "slow")]
    # a failed compile comes back as its exception, for the caller to report
    cpu = list(closed_loop._compiled_in_turn({"bad": Lowered("bad", False)}, gpu=False))
    assert isinstance(cpu[0][1][0], MemoryError)


def test_an_out_of_memory_case_is_saved_at_once(monkeypatch, tmp_path):
    # a memory-limit call's time box may end before any later case finishes: the failed
    # case (the figure it is after) must already be in the partial JSON, and a larger size
    # of the same case is not run
    import json

    import bench.closed_loop as closed_loop

    def out_of_memory(*args, **kwargs):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate")

    class Lowered:  # the case's program is never run, so none is compiled (30 s on CI)
        def compile(self):
            return "compiled"

    monkeypatch.setenv("BENCH_PARTIAL_DIR", str(tmp_path))
    monkeypatch.setattr(closed_loop, "prepare", lambda *a: (Lowered(), lambda: (), 5))
    monkeypatch.setattr(closed_loop, "measure", out_of_memory)
    monkeypatch.setattr(closed_loop, "numpy_aic_baseline", lambda *a: 1.0)
    res = closed_loop.run(quick=True, controllers=("plant-step",), batches=[2, 4], steps=5)
    assert res["throughput"] == []
    assert res["errors"]["plant-step@2"].startswith("RuntimeError: RESOURCE_EXHAUSTED")
    assert res["errors"]["plant-step@4"] == "not run: plant-step failed at 2 arms"
    (saved,) = tmp_path.glob("closed_loop_partial-*.json")
    assert json.loads(saved.read_text())["errors"] == res["errors"]


def test_the_gpu_suite_memory_limit_part_records_its_compiler_settings(tmp_path):
    # run here on a tiny case: the result, under the part's name, must say the remat pass
    # and (with --no-autotune) the autotuners were off; the flags override the part's own
    res = _run_gpu_suite(tmp_path, "memory_limit", "--no-autotune", "--controllers",
                         "plant-step", "--batches", "2", "--steps", "3")  # fmt: skip
    res = res["closed_loop_memory_limit-cpu.json"]
    assert [(r["controller"], r["batch"], r["n_steps"]) for r in res["throughput"]] == [
        ("plant-step", 2, 3)
    ]
    assert res["compiler_remat_pass"] is False
    assert "--xla_gpu_autotune_level=0" in res["xla_flags"]


def test_the_gpu_suite_aic_ratio_part_records_both_throughputs_and_their_ratio(tmp_path):
    # the target (plant + AIC at 1000x C MuJoCo + numpy): the part's JSON carries
    # the baseline, each row's ratio against it and the target's verdict, under its own name
    res = _run_gpu_suite(tmp_path, "aic_ratio", "--batches", "4", "--steps", "10",
                         "--box", "300")  # fmt: skip
    res = res["closed_loop_aic_ratio-cpu.json"]
    (row,) = res["throughput"]
    assert (row["controller"], row["batch"], row["n_steps"]) == ("aic", 4, 10)
    assert len(row["timed_s"]) == 3 and row["finite"]  # the part's best of 3 calls
    base = res["baseline_c_mujoco_numpy_aic_steps_per_s"]
    assert row["ratio_vs_c_mujoco_numpy_aic"] == row["arm_steps_per_s"] / base
    target = res["target"]
    assert target["ratio_vs_c_mujoco_numpy_aic"] == 1000.0 and target["best_batch"] == 4
    assert target["met"] is (row["ratio_vs_c_mujoco_numpy_aic"] >= 1000.0)
    assert res["device_kind"] and "--tag aic_ratio" in res["command"]


def test_bench_flags_reach_each_benchmarks_run(monkeypatch, tmp_path):
    # `python -m bench` passes the options given to run() as keyword arguments, names the
    # result with --tag, and refuses an option a benchmark does not take or a bad value
    import json

    import pytest

    import bench.__main__ as cli
    import bench.loop_overhead as loop_overhead

    seen = {}

    def fake_run(quick=False, batches=None, steps=None, repeats=3):
        seen.update(quick=quick, batches=batches, steps=steps, repeats=repeats)
        return {"rows": []}

    monkeypatch.setattr(loop_overhead, "run", fake_run)
    argv = ["--only", "loop_overhead", "--out", str(tmp_path), "--batches", "8,16",
            "--steps", "5", "--tag", "t"]  # fmt: skip
    assert cli.main(argv) == 0
    assert seen == {"quick": False, "batches": [8, 16], "steps": 5, "repeats": 3}
    assert json.loads((tmp_path / "loop_overhead_t-cpu.json").read_text())["rows"] == []
    assert cli.main([*argv, "--arm-chunk", "4"]) == 2  # loop_overhead takes no arm_chunk
    with pytest.raises(SystemExit):
        cli.parse(["--arm-chunks", "16,0"])


def test_compile_scaling_reports_the_bytes_of_each_size(monkeypatch, tmp_path):
    # bench/compile_scaling.py reports the bytes a size would need without running it: the
    # footprint must grow with the batch, and each row must be saved as it is compiled
    import json

    import bench.compile_scaling as compile_scaling

    monkeypatch.setenv("BENCH_PARTIAL_DIR", str(tmp_path))
    res = compile_scaling.run(controllers=["plant-step"], batches=[2, 4096])
    assert not res["errors"] and [r["batch"] for r in res["compile"]] == [2, 4096]
    small, big = res["compile"]
    assert big["device_bytes"] > 1000 * small["device_bytes"] / 2 > 0
    assert all(r["compile_s"] > 0 and r["n_steps"] == 20 for r in res["compile"])
    # the largest per-arm array has the batch axis; none of 4,096 arms passes 2^31 elements
    assert 4096 in big["largest_array_shape"] and not big["largest_array_past_int32"]
    assert big["largest_array_elements_per_arm"] >= 7
    (saved,) = tmp_path.glob("compile_scaling_partial-*.json")
    assert json.loads(saved.read_text())["compile"] == json.loads(json.dumps(res["compile"]))


def test_a_rollout_is_chunked_only_where_the_batch_is_larger_than_a_chunk():
    # the plant-only cases are never chunked, so their rows must not say they were
    from bench.closed_loop import chunk_for

    assert chunk_for(10**6, "aic", None) is None
    assert chunk_for(4096, "aic", 1024) == 1024
    assert chunk_for(1024, "aic", 1024) is None and chunk_for(4096, "plant-step", 1024) is None


def test_the_arm_chunk_benchmark_compares_each_chunk_with_one_vmap(monkeypatch):
    # one vmap first (the reference, ratio 1), then each chunk smaller than the batch;
    # a chunk as large as the batch is not run (it would be the one vmap again)
    from bench import arm_chunk

    monkeypatch.delenv("BENCH_PARTIAL_DIR", raising=False)
    res = arm_chunk.run(quick=True, arm_chunks=[64, 16], steps=5, repeats=2)
    assert not res["errors"]
    assert [(r["batch"], r["arm_chunk"]) for r in res["by_chunk"]] == [(64, None), (64, 16)]
    ref, chunked = res["by_chunk"]
    assert ref["ratio_vs_one_vmap"] == 1.0 and chunked["finite"]
    assert (
        len(chunked["rounds_s"]) == 2
        and chunked["arm_steps_per_s_best"] >= chunked["arm_steps_per_s"]
    )
    assert chunked["ratio_vs_one_vmap"] == chunked["arm_steps_per_s"] / ref["arm_steps_per_s"]
    # page faults a call and the cost of one are counted (64 arms' temporaries are too few
    # to compare the two programs by: the allocator may reuse them or not)
    assert min(r["minor_page_faults_per_call"] for r in res["by_chunk"]) >= 0
    assert res["fresh_page_fault_us"] > 0


def test_the_committed_benchmarks_page_is_what_the_committed_results_render_to(tmp_path):
    # docs/benchmarks.md is generated (from bench/results/*.json): a hand edit, or a result
    # change without a re-render, shows up here, and rendering twice must give the same
    # bytes (a page that changes on every render hides real changes in its diff)
    from pathlib import Path

    from bench import render

    root = Path(__file__).resolve().parent.parent
    pages = []
    for i in range(2):
        page = tmp_path / str(i) / "benchmarks.md"
        render.render(root / "bench" / "results", page)
        pages.append((page.read_bytes(), (page.parent / "img" / "throughput.png").read_bytes()))
    assert pages[0] == pages[1], "two renders of the same results differ"
    committed = (root / "docs" / "benchmarks.md").read_bytes()
    assert pages[0][0] == committed, (
        "docs/benchmarks.md is not what bench/results renders to: run "
        "`PYTHONPATH=. python -m bench --render-only`"
    )
    # the committed plot is not compared: its bytes depend on the matplotlib and FreeType
    # versions installed, which pyproject.toml does not pin


def test_tf32_emulation_rounds_the_products_inputs_and_nothing_else():
    from bench.vae_tf32 import tf32_emulated, to_tf32

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(k1, (8, 16), jnp.float32)
    b = jax.random.normal(k2, (16, 4), jnp.float32)

    def f(a, b):
        return {"prod": jnp.tanh(a) @ b, "sum": a.sum() + 1e-4}

    exact, emulated = f(a, b), jax.jit(tf32_emulated(f))(a, b)
    expect = to_tf32(jnp.tanh(a)) @ to_tf32(b)
    np.testing.assert_allclose(emulated["prod"], expect, rtol=1e-6)
    err = float(jnp.max(jnp.abs(emulated["prod"] - exact["prod"])))
    assert 1e-5 < err < 1e-2  # TF32 rounding: ~2^-11 relative per input
    np.testing.assert_array_equal(emulated["sum"], exact["sum"])  # no product: untouched
    # a product inside a call (jnp functions trace to nested jits) is rounded too
    g = jax.jit(tf32_emulated(lambda a, b: jax.jit(jnp.matmul)(a, b)))
    np.testing.assert_allclose(g(a, b), to_tf32(a) @ to_tf32(b), rtol=1e-6)
