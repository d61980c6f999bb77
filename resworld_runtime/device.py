"""Array operations that keep their data where a model's graphs run.

The engine glues the three stages with a few array operations: take one batch item
of a stage output, stack a batch of histories, check that a batch is finite. On the
host these are numpy (:class:`HostArrays`). With IO binding (:class:`DeviceArrays`)
the same operations run as tiny onnxruntime graphs on the model's execution
provider, so a session's cached stage outputs stay ``OrtValue`` s on the device and
only a new frame's inputs cross the bus; what comes back is the trajectories (and a
watched session's heatmap).

Both classes answer the same methods, so the engine has one code path; the tests run
both on the CPU provider and compare the plans.

The graphs (``resworld_runtime.device_graphs``) are built with the ``onnx`` package at first
use, one per operation and input count (a handful per server: the counts are batch
sizes times history length). ``onnx`` comes with the ``serve-gpu`` extra; the CPU
runtime image has neither, and the host path needs neither.
"""

from __future__ import annotations

from typing import Sequence, Union

import numpy as np
import onnxruntime as ort

from resworld_runtime.loader import RuntimeOptions, session_options

Array = Union[np.ndarray, ort.OrtValue]


def array_shape(a: Array) -> tuple[int, ...]:
    return tuple(a.shape()) if isinstance(a, ort.OrtValue) else tuple(a.shape)


def array_nbytes(a: Array) -> int:
    """Bytes the array holds, wherever it lives (float32 for OrtValues: the only cached type)."""
    if isinstance(a, ort.OrtValue):
        return int(np.prod(a.shape(), dtype=np.int64)) * np.dtype(_NUMPY_TYPES[a.data_type()]).itemsize
    return int(a.nbytes)


def to_host(a: Array) -> np.ndarray:
    """A numpy array (a device-to-host copy for an OrtValue, the array itself otherwise)."""
    return a.numpy() if isinstance(a, ort.OrtValue) else a


_NUMPY_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64, "tensor(int64)": np.int64}


class HostArrays:
    """The operations on numpy arrays (the default path: graphs run with host inputs and outputs)."""

    on_device = False

    def put(self, array: Array) -> np.ndarray:
        return to_host(array)

    def take(self, batch: np.ndarray, index: int) -> np.ndarray:
        """``batch[index]`` as an array of its own (a view would pin the whole batch)."""
        return batch[index].copy()

    def stack(self, items: Sequence[Array], leading: tuple[int, ...]) -> np.ndarray:
        """``items`` (all of one shape) stacked and reshaped to ``leading + item shape``."""
        stacked = np.stack([to_host(x) for x in items])
        return stacked.reshape(leading + stacked.shape[1:])

    def reshape(self, x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        return x.reshape(shape)

    def finite_rows(self, batch: np.ndarray) -> np.ndarray:
        """(len(batch),) bool: whether each item of ``batch`` holds only finite numbers."""
        return np.isfinite(batch.reshape(len(batch), -1)).all(axis=1)


class DeviceArrays:
    """The same operations as small onnxruntime graphs on ``options``' first provider.

    Inputs that are numpy arrays (a frame loaded from an external history store) are
    copied to the device once per use; OrtValues are bound where they live.
    """

    on_device = True

    def __init__(self, options: RuntimeOptions):
        options.check()
        import resworld_runtime.device_graphs  # noqa: F401  (without onnx: a clear error at start-up, not at the first plan)

        self.options = options
        self._sessions: dict[tuple[str, int], ort.InferenceSession] = {}

    def put(self, array: Array) -> ort.OrtValue:
        if isinstance(array, ort.OrtValue):
            return array
        return ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(array), self.options.device, self.options.device_id)

    def _run(self, session: ort.InferenceSession, feeds: dict[str, Array]) -> list[ort.OrtValue]:
        binding = session.io_binding()
        for name, value in feeds.items():
            binding.bind_ortvalue_input(name, self.put(value))
        for out in session.get_outputs():
            binding.bind_output(out.name, self.options.device, self.options.device_id)
        session.run_with_iobinding(binding)
        return binding.get_outputs()

    def take(self, batch: ort.OrtValue, index: int) -> ort.OrtValue:
        return self._run(self._session("take", 1), {"x": batch, "index": np.array([index], np.int64)})[0]

    def stack(self, items: Sequence[Array], leading: tuple[int, ...]) -> ort.OrtValue:
        shape = np.array(leading + array_shape(items[0]), np.int64)
        feeds: dict[str, Array] = {f"x{i}": x for i, x in enumerate(items)}
        feeds["shape"] = shape
        return self._run(self._session("stack", len(items)), feeds)[0]

    def reshape(self, x: ort.OrtValue, shape: tuple[int, ...]) -> ort.OrtValue:
        return self._run(self._session("reshape", 1), {"x": x, "shape": np.array(shape, np.int64)})[0]

    def finite_rows(self, batch: ort.OrtValue) -> np.ndarray:
        # x * 0 is 0 for a finite x and NaN for inf or NaN; one float per item crosses the bus
        sums = self._run(self._session("finite", 1), {"x": batch})[0].numpy()
        return np.isfinite(sums)

    def _session(self, op: str, count: int) -> ort.InferenceSession:
        key = (op, count)
        if key not in self._sessions:
            self._sessions[key] = self._build(op, count)
        return self._sessions[key]

    def _build(self, op: str, count: int) -> ort.InferenceSession:
        from resworld_runtime.device_graphs import graph  # needs onnx (the serve-gpu extra)

        so = session_options(self.options)  # the model's threads, arena and spinning settings
        return ort.InferenceSession(graph(op, count), sess_options=so, providers=self.options.provider_list())


def arrays_for(options: RuntimeOptions) -> HostArrays | DeviceArrays:
    """The operations that match how ``options`` runs the graphs."""
    return DeviceArrays(options) if options.io_binding else HostArrays()
