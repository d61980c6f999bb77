"""What the numbers were measured on: CPU, cores, ISA extensions, load, library versions."""

from __future__ import annotations

import os
import platform
import resource
from pathlib import Path
from typing import Any

# /proc/cpuinfo flag -> what it enables for this model
ISA_FLAGS: dict[str, str] = {
    "avx2": "AVX2 fp32",
    "fma": "FMA",
    "avx512f": "AVX-512 fp32",
    "avx512_vnni": "AVX-512 VNNI int8 dot products",
    "avx_vnni": "AVX VNNI (256-bit) int8",
    "avx512_bf16": "AVX-512 bf16 dot products",
    "avx512_fp16": "AVX-512 fp16 arithmetic",
    "f16c": "fp16 <-> fp32 conversion",
    "amx_tile": "AMX tiles",
    "amx_int8": "AMX int8 matmul",
    "amx_bf16": "AMX bf16 matmul",
}


def _cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str | None, set[str], int | None, float | None]:
    """(model name, flags, physical cores, MHz of the first CPU) from /proc/cpuinfo."""
    try:
        text = Path(path).read_text()
    except OSError:
        return platform.processor() or None, set(), None, None
    model, flags, mhz = None, set(), None
    cores: set[tuple[str, str]] = set()
    phys = core = None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if key == "model name" and model is None:
            model = value
        elif key == "flags" and not flags:
            flags = set(value.split())
        elif key == "cpu MHz" and mhz is None:
            try:
                mhz = float(value)
            except ValueError:
                pass
        elif key == "physical id":
            phys = value
        elif key == "core id":
            core = value
        elif not line.strip() and core is not None:
            cores.add((phys or "0", core))
            phys = core = None
    if core is not None:
        cores.add((phys or "0", core))
    return model, flags, (len(cores) or None), mhz


def _meminfo_bytes(key: str = "MemTotal") -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("numpy", "onnxruntime", "torch", "onnx", "fastapi", "uvicorn"):
        try:
            module = __import__(name)
            out[name] = getattr(module, "__version__", None)
        except ImportError:
            out[name] = None
    return out


def cpu_flags() -> set[str]:
    return _cpuinfo()[1]


def load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages (None where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def cpu_seconds() -> tuple[float, float] | None:
    """(CPU seconds the whole machine has been busy, CPU seconds of this process and its reaped
    children) now; the difference of two readings is what other processes used in between."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    ticks = [int(x) for x in fields]
    busy = sum(ticks) - ticks[3] - (ticks[4] if len(ticks) > 4 else 0)  # all but idle and iowait
    own = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return busy / os.sysconf("SC_CLK_TCK"), sum(u.ru_utime + u.ru_stime for u in own)


def foreign_cpu_share(start: tuple[float, float] | None, end: tuple[float, float] | None, wall_s: float, cpus: int) -> float | None:
    """The share of the machine's CPU time between two :func:`cpu_seconds` readings that went to
    processes outside this run (its servers, children and quantiser included in the run)."""
    if start is None or end is None or wall_s <= 0:
        return None
    foreign = (end[0] - start[0]) - (end[1] - start[1])
    return max(0.0, foreign) / (wall_s * max(1, cpus))


def describe(threads: int) -> dict[str, Any]:
    """The machine description at the top of every report."""
    model, flags, physical, mhz = _cpuinfo()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    load = load_average()
    info: dict[str, Any] = {
        "cpu_model": model,
        "cpu_mhz": mhz,
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable,
        "physical_cores": physical,
        "threads_used": threads,
        "hypervisor": "hypervisor" in flags,
        "isa": {flag: flag in flags for flag in ISA_FLAGS},
        "memory_bytes": _meminfo_bytes(),
        "load_average_at_start": load,
        "niceness": os.nice(0) if hasattr(os, "nice") else None,
        "platform": platform.platform(),
        "versions": _versions(),
    }
    try:
        import torch

        info["torch_threads_backend"] = torch.__config__.parallel_info().splitlines()[0:3]
    except Exception:  # torch missing or its info changed shape: informational only
        pass
    return info


def default_threads() -> int:
    """Physical cores this process may use (hyperthreads do not help these convolutions)."""
    _, _, physical, _ = _cpuinfo()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    return max(1, min(usable, physical or usable))
