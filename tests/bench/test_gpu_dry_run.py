"""``resworld bench gpu`` without a GPU: the dry run end to end, the refusals, and ``make -n bench-gpu``.

The dry run is the GPU run with the CPU provider in every GPU provider's place (IO
binding on the CPU provider), PyTorch on the CPU and ``torch.compile`` with the
``eager`` backend: exports, sessions, the stateful frame at batch 1 and 2 (the
history taken apart and stacked per session), the side-by-side rounds and the
report. Only tiny: the official export and its CPU frames take minutes here. The
tiny export is the shipped one, which the benchmark's cache reuses because it is
the same config and weights (``bench.models.prepare_model``). Nothing here looks
at how fast anything was.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from bench import gpu

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory):
    from resworld_cli import main

    out = tmp_path_factory.mktemp("gpu")
    shutil.copytree(ROOT / "weights" / "tiny-export", out / "cache" / "tiny-warp")
    json_path = out / "gpu.json"
    code = main(["bench", "gpu", "--dry-run", "--configs", "tiny", "--batches", "1,2", "--cache-dir", str(out / "cache"),
                 "--checkpoint", str(ROOT / "weights" / "tiny.safetensors"), "--json", str(json_path)])
    return code, json.loads(json_path.read_text()), json_path.with_suffix(".md").read_text()


def test_the_dry_run_runs_every_variant_at_every_batch(dry_run):
    code, doc, _ = dry_run
    assert code == 0
    assert doc["dry_run"] is True and doc["ran_on_gpu"] is False
    (tiny,) = doc["configs"]
    assert tiny["model"]["reused_export"] is True
    assert [b["batch"] for b in tiny["batches"]] == [1, 2]
    for b in tiny["batches"]:
        rows = {r["variant"]: r for r in b["rows"]}
        assert set(rows) == {v.name for v in gpu.VARIANTS}
        for v in gpu.VARIANTS:
            row = rows[v.name]
            assert "error" not in row, row
            if v.batches is not None and b["batch"] not in v.batches:
                assert "compile time" in row["skipped"]
                continue
            assert row["timing"]["repeats"] == 1
            # every engine plans what onnxruntime on the CPU plans, the history kept wherever it keeps it
            assert row["max_abs_diff_vs_cpu"] < 1e-3, (v.name, b["batch"], row["max_abs_diff_vs_cpu"])
            assert row["x_vs_best_torch"] > 0
        assert b["best_torch"] in gpu.TORCH_VARIANTS
        # the providers asked for are substituted, and said so by the sessions themselves
        assert rows["onnxruntime TensorRT fp16, IO binding"]["info"]["sessions"]["head"] == ["CPUExecutionProvider"]
        assert rows["torch.compile (CUDA, inductor)"].get("info", {}).get("compile_backend") in (None, "eager")


def test_the_dry_run_report_says_it_measured_nothing(dry_run):
    _, doc, text = dry_run
    assert "Dry run on the CPU" in text and "measure nothing" in text
    assert "| 2 | onnxruntime CUDA, IO binding |" in text
    assert "| 2 | torch.compile (CUDA, inductor) | - |" in text
    assert doc["command"].startswith("resworld bench gpu --configs tiny --batches 1,2")
    assert "--dry-run" in doc["command"]


def test_the_benchmarks_page_section_renders_a_run(dry_run):
    _, doc, _ = dry_run
    text = gpu.summary_section({**doc, "ran_on_gpu": True})
    assert "| tiny | 1 | " in text and "(1.00x)" in text  # the best PyTorch against itself
    assert "Not yet run" not in text


def test_a_dry_run_cannot_rewrite_docs(capsys):
    from resworld_cli import main

    assert main(["bench", "gpu", "--dry-run", "--write-docs"]) == 2
    assert "a dry run measures nothing" in capsys.readouterr().err


def test_without_a_gpu_the_run_refuses_and_says_what_is_missing(tmp_path, monkeypatch, capsys):
    from resworld_cli import main

    monkeypatch.setenv("PATH", str(tmp_path))  # no nvidia-smi on this PATH, whatever the machine has
    assert main(["bench", "gpu", "--configs", "tiny", "--json", str(tmp_path / "g.json")]) == 2
    err = capsys.readouterr().err
    assert "no GPU run possible here" in err and "nvidia-smi not found" in err
    assert not (tmp_path / "g.json").exists()


def test_bad_options_are_named(capsys):
    with pytest.raises(ValueError, match="configs"):
        gpu.GpuBenchConfig(configs=("huge",))
    with pytest.raises(ValueError, match="batches"):
        gpu.GpuBenchConfig(batches=(0,))


def test_make_n_bench_gpu_prints_the_steps(tmp_path):
    """Device check first, then the venv of its own (CUDA torch, the GPU onnxruntime in place of the CPU one,
    TensorRT), then the run that writes the docs."""
    venv = tmp_path / "venv-gpu"
    out = subprocess.run(["make", "-n", "-B", "bench-gpu", f"GPU_VENV={venv}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()

    def at(text: str) -> int:
        hits = [i for i, line in enumerate(lines) if text in line]
        assert hits, f"{text!r} not in make -n bench-gpu:\n{out.stdout}"
        return hits[0]

    order = [at("nvidia-smi -L"), at(f"-m venv {venv}"), at("pip install -q --disable-pip-version-check torch==2.13.0"),
             at("-e '.[dev]'"), at("pip uninstall -q -y onnxruntime"), at("onnxruntime-gpu tensorrt"),
             at("torch.version.cuda"), at(f"{venv}/bin/resworld bench gpu --budget-s 330 --write-docs")]
    assert order == sorted(order), out.stdout
    assert not any(".venv/bin/python -m pip" in line for line in lines)  # the host's CPU venv is never touched


def test_the_committed_page_is_the_plan_or_a_gpu_run():
    """docs/BENCHMARKS-GPU.md is what the code renders: the pending plan until a GPU run has replaced it."""
    doc = json.loads((ROOT / gpu.DOCS_JSON).read_text())
    page = (ROOT / gpu.DOCS_MARKDOWN).read_text()
    from bench.report import owned_sections

    section = owned_sections((ROOT / gpu.BENCHMARKS_PAGE).read_text())[gpu.PAGE_SECTION]
    if doc["ran_on_gpu"]:
        assert doc["dry_run"] is False and doc["configs"]
        assert page == gpu.markdown(doc, doc["command"])
        assert section == gpu.summary_section(doc).strip()
    else:
        assert page == gpu.markdown(gpu.pending_doc(), gpu.DOCS_COMMAND)
        assert "Not yet run on a GPU" in page and "Not yet run on a GPU" in section
        assert section == gpu.summary_section(gpu.pending_doc()).strip()
