"""``RuntimeOptions``: providers and their options, the CPU arena, and the IO-binding path.

The IO-binding path is the one a GPU provider serves through (OrtValues bound where
they live); onnxruntime's CPU provider runs it too, so here it must give exactly the
plans of the plain ``session.run`` path.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

from resworld_runtime.loader import RuntimeOptions, load_model, session_options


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

    from resworld_runtime.offline import plan_offline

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
        # the bound engine keeps the new frame's features on the device, not in numpy
        assert isinstance(a.cached.features, np.ndarray) and isinstance(b.cached.features, ort.OrtValue)
        assert np.array_equal(a.cached.features, b.cached.features.numpy())
        assert a.cached.nbytes == b.cached.nbytes and a.cached.to_bytes() == b.cached.to_bytes()


@pytest.mark.parametrize("mode", ["warp", "project"])
def test_a_stream_with_device_history_plans_as_the_host_path(export_tiny, mode):
    """Frames one after another, each planned with the history the engine cached before:
    on the device (OrtValues) against numpy, and with a frame loaded back from a store's
    bytes (numpy) mixed into the device history."""
    from bench.stateful import frame_input
    from bench.workload import build_workload
    from service.engine import CachedFrame, Engine, PlanJob

    exp = export_tiny(mode, "gridsample")
    plain = Engine(load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1)), max_batch_size=2)
    bound = Engine(load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1, io_binding=True)), max_batch_size=2)
    work = build_workload(exp.cfg, plain.runtime.run, seed=2)
    t = work.num_frames
    spacing = exp.cfg.history_spacing_s
    host_history: list = [None] * (t - 1)
    device_history: list = [None] * (t - 1)
    for step, f in enumerate(range(t - 1, -1, -1)):  # oldest first
        frame = frame_input(work, f, -f * spacing)
        a = plain.run_batch([PlanJob(frame, list(host_history))])[0]
        b = bound.run_batch([PlanJob(frame, list(device_history))])[0]
        assert np.array_equal(a.final_trajectory, b.final_trajectory) and np.array_equal(a.prior_trajectory, b.prior_trajectory)
        assert a.non_finite() is None and b.non_finite() is None
        host_history = [a.cached] + host_history[:-1]
        # every second frame as a replica that loaded it from the history store would hold it
        cached = CachedFrame.from_bytes(b.cached.to_bytes()) if step % 2 else b.cached
        device_history = [cached] + device_history[:-1]
    assert any(isinstance(h.features, ort.OrtValue) for h in device_history if h)


def test_device_operations_match_numpy():
    from resworld_runtime.device import DeviceArrays, HostArrays

    rng = np.random.default_rng(0)
    batch = rng.standard_normal((3, 4, 5, 6)).astype(np.float32)
    host, device = HostArrays(), DeviceArrays(RuntimeOptions(intra_op_threads=1, io_binding=True))
    on_device = device.put(batch)
    items_h = [host.take(batch, i) for i in (2, 0, 1, 1)]
    items_d = [device.take(on_device, i) for i in (2, 0, 1, 1)]
    assert all(np.array_equal(h, d.numpy()) for h, d in zip(items_h, items_d))
    mixed = items_d[:2] + items_h[2:]  # numpy items are copied to the device on use
    assert np.array_equal(host.stack(items_h, (2, 2)), device.stack(mixed, (2, 2)).numpy())
    assert np.array_equal(host.reshape(batch, (3, 4, 30)), device.reshape(on_device, (3, 4, 30)).numpy())
    bad = batch.copy()
    bad[0, 1, 2, 3], bad[2, 0, 0, 0] = np.inf, np.nan
    expected = [False, True, False]
    assert host.finite_rows(bad).tolist() == expected == device.finite_rows(device.put(bad)).tolist()
    assert device.finite_rows(device.put(np.full((2, 3), 3e38, np.float32))).tolist() == [True, True]


def test_a_non_finite_device_feature_is_caught_without_copying_it_back(export_tiny, monkeypatch):
    from bench.stateful import frame_input
    from bench.workload import build_workload
    from resworld_runtime.device import DeviceArrays
    from service.engine import Engine, PlanJob

    exp = export_tiny("warp", "gridsample")
    engine = Engine(load_model(exp.model_dir, RuntimeOptions(intra_op_threads=1, io_binding=True)), max_batch_size=2)
    work = build_workload(exp.cfg, engine.runtime.run, seed=2)
    real = DeviceArrays.finite_rows

    def poisoned(self, batch):  # the new frames' features as if the second one overflowed
        host = batch.numpy().copy()
        host[1].flat[0] = np.inf
        return real(self, self.put(host))

    monkeypatch.setattr(DeviceArrays, "finite_rows", poisoned)
    frame = frame_input(work, 0, 0.0)
    jobs = [PlanJob(frame, [None] * (work.num_frames - 1)) for _ in range(2)]
    ok, bad = engine.run_batch(jobs)
    assert ok.non_finite() is None
    assert bad.non_finite() == "cached features (the frame's bev or frustum)"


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
