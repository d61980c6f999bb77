"""``RuntimeOptions``: providers and their options, the CPU arena, and the IO-binding path.

The IO-binding path is the one a GPU provider serves through (OrtValues bound where
they live); onnxruntime's CPU provider runs it too, so here it must give exactly the
plans of the plain ``session.run`` path.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from export.runtime import RuntimeOptions, load_model, session_options


@pytest.mark.parametrize(
    "options, field",
    [
        (RuntimeOptions(providers=()), "providers"),
        (RuntimeOptions(providers=("CUDAExecutionProvder",)), "providers"),
        (RuntimeOptions(provider_options={"CUDAExecutionProvider": {"device_id": "0"}}), "provider_options"),
        (RuntimeOptions(arena_extend_strategy="doubling"), "arena_extend_strategy"),
        (RuntimeOptions(graph_optimization="max"), "graph_optimization"),
    ],
)
def test_bad_options_are_refused_naming_the_field(options, field):
    with pytest.raises(ValueError, match=field):
        options.check()
    with pytest.raises(ValueError, match=field):
        session_options(options)


def test_provider_list_and_device():
    cpu = RuntimeOptions()
    assert cpu.provider_list() == [("CPUExecutionProvider", {})] and cpu.device == "cpu" and cpu.device_id == 0
    gpu = RuntimeOptions(
        providers=("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"),
        provider_options={"TensorrtExecutionProvider": {"device_id": "1", "trt_fp16_enable": "False"},
                          "CUDAExecutionProvider": {"device_id": "1"}},
    )
    gpu.check()
    assert gpu.device == "cuda" and gpu.device_id == 1
    assert gpu.provider_list()[-1] == ("CPUExecutionProvider", {})  # the CPU fallback, no options


def test_cpu_arena_settings_reach_the_session_options():
    assert session_options(RuntimeOptions()).enable_cpu_mem_arena is True
    assert session_options(RuntimeOptions(enable_cpu_mem_arena=False)).enable_cpu_mem_arena is False
    so = session_options(RuntimeOptions(arena_extend_strategy="same_as_requested"))
    # the growth policy lives on the shared environment arena the session is told to use
    assert so.get_session_config_entry("session.use_env_allocators") == "1"
    assert session_options(RuntimeOptions(enable_cpu_mem_arena=False, arena_extend_strategy="same_as_requested")).enable_cpu_mem_arena is False


def test_a_session_without_arena_or_with_the_shared_arena_computes_the_same(tiny_export):
    from tests.conftest import make_inputs

    from export.pipeline import plan_offline

    inputs = make_inputs(tiny_export.cfg, batch=1, seed=3)
    plans = []
    for options in (RuntimeOptions(intra_op_threads=1), RuntimeOptions(intra_op_threads=1, enable_cpu_mem_arena=False),
                    RuntimeOptions(intra_op_threads=1, arena_extend_strategy="same_as_requested")):
        runtime = load_model(tiny_export.model_dir, options)
        plans.append(plan_offline(runtime.run, tiny_export.manifest.config, **inputs)["final_trajectory"])
    assert np.array_equal(plans[0], plans[1]) and np.array_equal(plans[0], plans[2])


def test_io_binding_outputs_are_ortvalues_that_feed_the_next_graph(tiny_export):
    from bench.workload import build_workload

    plain = load_model(tiny_export.model_dir, RuntimeOptions(intra_op_threads=1))
    bound = load_model(tiny_export.model_dir, RuntimeOptions(intra_op_threads=1, io_binding=True))
    work = build_workload(tiny_export.cfg, plain.run, seed=0)
    feeds = work.image_feeds(0)
    values = bound.run_values("image_stage", **feeds)
    assert isinstance(values["frustum"], ort.OrtValue) and values["frustum"].device_name().lower() == "cpu"
    assert np.array_equal(values["frustum"].numpy(), plain.run("image_stage", **feeds)["frustum"])
    # a stage output bound as the next graph's input without a trip through numpy
    bev_feeds = work.bev_feeds(0, plain.run("image_stage", **feeds)["frustum"])
    on_device = {**bev_feeds, "frustum": values["frustum"]}
    assert np.array_equal(bound.run_values("bev_stage", **on_device)["bev"].numpy(), plain.run("bev_stage", **bev_feeds)["bev"])
    with pytest.raises(ValueError, match="missing inputs"):
        bound.run_values("bev_stage", frustum=values["frustum"])


@pytest.mark.parametrize("mode", ["warp", "project"])
def test_the_engine_plans_the_same_through_io_binding(export_tiny, mode):
    from bench.stateful import engine_job
    from bench.workload import build_workload
    from service.engine import Engine

    exp = export_tiny(mode, "gridsample")
    plain = load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1))
    bound = load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1, io_binding=True))
    work = build_workload(exp.cfg, plain.run, seed=1)
    outputs = []
    for runtime in (plain, bound):
        engine = Engine(runtime, max_batch_size=2)
        job = engine_job(engine, work, exp.cfg.history_spacing_s)  # history cached by this engine's own frames
        outputs.append(engine.run_batch([job, job]))
    for a, b in zip(*outputs):
        assert np.array_equal(a.final_trajectory, b.final_trajectory)
        assert np.array_equal(a.prior_trajectory, b.prior_trajectory)
        assert np.array_equal(a.cached.features, b.cached.features)


def test_service_settings_carry_the_runtime_fields_and_refuse_bad_ones(tmp_path):
    from pydantic import ValidationError

    from service.settings import Settings

    s = Settings(model_dir=tmp_path, providers=["CUDAExecutionProvider", "CPUExecutionProvider"],
                 provider_options={"CUDAExecutionProvider": {"device_id": "0"}}, io_binding=True,
                 enable_cpu_mem_arena=False, arena_extend_strategy="same_as_requested")
    options = RuntimeOptions(providers=tuple(s.providers), provider_options=s.provider_options, io_binding=s.io_binding,
                             enable_cpu_mem_arena=s.enable_cpu_mem_arena, arena_extend_strategy=s.arena_extend_strategy)
    options.check()
    assert options.device == "cuda" and Settings(model_dir=tmp_path).providers == ["CPUExecutionProvider"]
    with pytest.raises(ValidationError, match="provider_options"):
        Settings(model_dir=tmp_path, provider_options={"CUDAExecutionProvider": {"device_id": "0"}})
    with pytest.raises(ValidationError, match="arena_extend_strategy"):
        Settings(model_dir=tmp_path, arena_extend_strategy="doubling")
