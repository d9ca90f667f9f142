"""The benchmarks' own helpers (the benchmarks themselves run in bench/, not here)."""

import jax
import jax.numpy as jnp

from bench.common import kernels_per_run


def _scan_hlo(n: int) -> str:
    def body(x, _):
        # a sort is never fused with its neighbours: at least one kernel per iteration
        return jnp.sort(jnp.sin(x) * 1.5 + x[::-1]), None

    f = jax.jit(lambda x: jax.lax.scan(body, x, None, length=n)[0])
    return f.lower(jnp.arange(16.0)).compile().as_text()


def _run_gpu_suite(tmp_path, part: str, **env_vars: str):
    """Run ``bash bench/gpu_suite.sh OUT <part>`` on this machine with ``env_vars`` (results in
    ``tmp_path/r``, ``XLA_FLAGS`` and the remat setting cleared); returns OUT. The suite makes
    the GPU figures on the device machine, where a broken script costs a device call."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "BENCH_TMP": str(tmp_path / "r"),
        **env_vars,
    }
    env.pop("XLA_FLAGS", None)
    env.pop("JAX_COMPILER_ENABLE_REMAT_PASS", None)
    out = tmp_path / "out"
    subprocess.run(["bash", "bench/gpu_suite.sh", str(out), part], cwd=root, env=env,
                   check=True, capture_output=True, timeout=400)  # fmt: skip
    return out


def test_kernels_per_run_counts_a_loop_body_once_per_trip():
    a, b = kernels_per_run(_scan_hlo(7)), kernels_per_run(_scan_hlo(14))
    per_trip = (b - a) / 7
    assert per_trip >= 1 and per_trip == int(per_trip)
    assert a - 7 * per_trip >= 0  # what runs once, outside the loop


def test_the_readings_floor_runs_the_readings(monkeypatch):
    # bench/closed_loop.py's floors: the noise draw must be part of the timed program (an
    # unused scan output is dropped by XLA, and the floor then measured nothing)
    import bench.closed_loop as closed_loop

    monkeypatch.setenv("BENCH_STEPS", "10")
    res = closed_loop.run(
        quick=True, controllers=("plant-step", "plant-step+readings"), batches=[2], plants=["sweep"]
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

    monkeypatch.setenv("BENCH_STEPS", "5")
    monkeypatch.setenv("BENCH_PARTIAL_DIR", str(tmp_path))
    monkeypatch.setattr(closed_loop, "prepare", lambda *a: (Lowered(), lambda: (), 5))
    monkeypatch.setattr(closed_loop, "measure", out_of_memory)
    res = closed_loop.run(quick=True, controllers=("plant-step",), batches=[2, 4], plants=["sweep"])
    assert res["throughput"] == []
    assert res["errors"]["plant-step@2@sweep"].startswith("RuntimeError: RESOURCE_EXHAUSTED")
    assert res["errors"]["plant-step@4@sweep"] == "not run: plant-step failed at 2 arms"
    (saved,) = tmp_path.glob("closed_loop_partial-*.json")
    assert json.loads(saved.read_text())["errors"] == res["errors"]


def test_the_gpu_suite_memory_part_records_its_compiler_settings(tmp_path):
    # its `mem` part, run here on a tiny case, must leave a result whose metadata says the
    # remat pass and the autotuners were off (attempts 24 and 25)
    import json
    import tarfile

    out = _run_gpu_suite(tmp_path, "mem", BENCH_STEPS="3", BENCH_CONTROLLERS="plant-step",
                         BENCH_BATCHES="2", BENCH_PLANTS="sweep", CLOSED_S="300")  # fmt: skip
    with tarfile.open(out / "results-mem.tgz") as tar:
        res = json.load(tar.extractfile("./closed_loop-cpu.json"))
    assert [r["batch"] for r in res["throughput"]] == [2]
    assert res["compiler_remat_pass"] is False
    assert "--xla_gpu_autotune_level=0" in res["xla_flags"]


def test_compile_scaling_reports_the_bytes_of_each_size(monkeypatch, tmp_path):
    # bench/compile_scaling.py reports the bytes a size would need without running it: the
    # footprint must grow with the batch, and each row must be saved as it is compiled
    import json

    import pytest

    import bench.compile_scaling as compile_scaling

    monkeypatch.setenv("BENCH_PARTIAL_DIR", str(tmp_path))
    res = compile_scaling.run(controllers=["plant-step"], batches=[2, 4096], plants=["sweep"])
    assert not res["errors"] and [r["batch"] for r in res["compile"]] == [2, 4096]
    small, big = res["compile"]
    assert big["device_bytes"] > 1000 * small["device_bytes"] / 2 > 0
    assert all(r["compile_s"] > 0 and r["n_steps"] == 20 for r in res["compile"])
    # the largest per-arm array has the batch axis; none of 4,096 arms passes 2^31 elements
    assert 4096 in big["largest_array_shape"] and not big["largest_array_past_int32"]
    assert big["largest_array_elements_per_arm"] >= 7
    (saved,) = tmp_path.glob("compile_scaling_partial-*.json")
    assert json.loads(saved.read_text())["compile"] == json.loads(json.dumps(res["compile"]))
    with pytest.raises(ValueError, match="unknown plant"):
        compile_scaling.run(plants=["moon"])


def test_arm_chunk_asked_reads_bench_arm_chunk(monkeypatch):
    # $BENCH_ARM_CHUNK chunks a controller's rollout only where the batch is larger than a
    # chunk; the plant-only cases are never chunked, so their rows must not say they were
    import pytest

    from bench.closed_loop import arm_chunk_asked

    monkeypatch.delenv("BENCH_ARM_CHUNK", raising=False)
    assert arm_chunk_asked(10**6, "aic") is None
    monkeypatch.setenv("BENCH_ARM_CHUNK", "1024")
    assert arm_chunk_asked(4096, "aic") == 1024
    assert arm_chunk_asked(1024, "aic") is None and arm_chunk_asked(4096, "plant-step") is None
    monkeypatch.setenv("BENCH_ARM_CHUNK", "0")
    with pytest.raises(ValueError, match="BENCH_ARM_CHUNK"):
        arm_chunk_asked(4096, "aic")


def test_the_gpu_suite_limit_part_keeps_each_controllers_result_and_its_settings(tmp_path):
    # the `limit` part runs the `chunk` part (attempt 26: one closed loop per controller in
    # arm chunks) twice, MAIC-GP's specs, then MAIC-VAE's with the autotuners off. Each
    # controller's result must survive the next under its own name, its rows saying they
    # were chunked; the two runs name their JSON alike, so each must land in its own
    # folder, with the remat pass off in both and the autotune flag only in the second's
    import json
    import tarfile

    out = _run_gpu_suite(tmp_path, "limit",
                         LIMIT_GP_SPEC="aic:300:sweep:4:10:8 plant-step:300:sweep:4:10:2",
                         LIMIT_VAE_SPEC="plant-step:300:sweep:4:3:4")  # fmt: skip
    with tarfile.open(out / "gp" / "results-chunk.tgz") as tar:
        aic = json.load(tar.extractfile("./closed_loop_chunk_aic-cpu.json"))
        plant = json.load(tar.extractfile("./closed_loop_chunk_plant_step-cpu.json"))
    with tarfile.open(out / "vae" / "results-chunk.tgz") as tar:
        second = json.load(tar.extractfile("./closed_loop_chunk_plant_step-cpu.json"))
    assert [(r["batch"], r["arm_chunk"]) for r in aic["throughput"]] == [(8, 4)]
    assert [r["batch"] for r in plant["throughput"]] == [2] and not plant["errors"]
    assert [r["batch"] for r in second["throughput"]] == [4]
    assert aic["compiler_remat_pass"] is False is second["compiler_remat_pass"]
    assert "autotune" not in aic.get("xla_flags", "")
    assert "--xla_gpu_autotune_level=0" in second["xla_flags"]


def test_the_arm_chunk_benchmark_compares_each_chunk_with_one_vmap(monkeypatch):
    # one vmap first (the reference, ratio 1), then each chunk smaller than the batch;
    # a chunk as large as the batch is not run (it would be the one vmap again)
    import pytest

    from bench import arm_chunk

    monkeypatch.setenv("BENCH_ARM_CHUNKS", "64,16")
    monkeypatch.setenv("BENCH_STEPS", "5")
    monkeypatch.setenv("BENCH_REPEATS", "2")
    for var in ("BENCH_CONTROLLERS", "BENCH_BATCHES", "BENCH_PLANTS", "BENCH_PARTIAL_DIR"):
        monkeypatch.delenv(var, raising=False)
    res = arm_chunk.run(quick=True)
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
    monkeypatch.setenv("BENCH_ARM_CHUNKS", "16,0")
    with pytest.raises(ValueError, match="BENCH_ARM_CHUNKS"):
        arm_chunk.run(quick=True)


def test_the_committed_benchmarks_page_is_what_the_committed_results_render_to(tmp_path):
    # docs/benchmarks.md is generated (from bench/results/*.json and docs/performance.md):
    # a hand edit, or a result or narrative change without a re-render, shows up here, and
    # rendering twice must give the same bytes (a page that changes on every render hides
    # real changes in its diff)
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
