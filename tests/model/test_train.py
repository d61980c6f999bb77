"""Training: loss goes down, checkpoints load, EMA is right, resume is exact and checked,
progress lines, evaluation curves and the compute summary."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import json
from dataclasses import replace
import os
import re

from model.checkpoint import load_checkpoint
from model.config import get_config
from model.train import EMA, ResumeMismatchError, TrainConfig, Trainer, format_duration, progress_line
from tests.conftest import make_inputs


def small_cfg():
    return get_config("tiny").replace(image__height=32, image__width=64, bev__rows=32, bev__cols=32)


def small_samples(n: int = 4) -> list[dict]:
    cfg = small_cfg()
    out = []
    for i in range(n):
        x = make_inputs(cfg, batch=1, seed=i)
        s = {k: v[0] for k, v in x.items()}
        s["gt_future"] = np.tile([[0.2, 2.5]], (6, 1)).astype(np.float32)
        s["gt_valid"] = np.ones(6, bool)
        s["depth"] = np.random.default_rng(i).uniform(0, 40, (6, 32, 64)).astype(np.float32)
        # one vehicle 6 m ahead for the collision metric of the evaluations during training
        s["agent_boxes"] = np.tile([[[0.0, 6.0, 4.5, 1.9, np.pi / 2]]], (6, 1, 1))
        s["agent_valid"] = np.ones((6, 1), bool)
        out.append(s)
    return out


def test_two_steps_lower_the_loss_and_write_a_loadable_checkpoint(tmp_path):
    cfg = small_cfg()
    samples = small_samples(2)
    tc = TrainConfig(steps=2, batch_size=2, lr=1e-3, warmup_steps=0, checkpoint_every=1, ema_ramp=1.0)
    trainer = Trainer(cfg, tc, samples, tmp_path)
    trainer.run(progress=False)
    hist = trainer.state.history
    assert len(hist) == 2 and hist[1]["plan"] < hist[0]["plan"]  # same batch twice: the loss must fall
    for name in ("model.safetensors", "ema.safetensors"):
        cfg2, model = load_checkpoint(tmp_path / name)
        assert cfg2 == cfg
    assert (tmp_path / "log.csv").is_file() and (tmp_path / "curves.png").is_file()


def test_channels_last_layout_computes_the_same_network(tmp_path):
    """The faster layout changes memory order only: the same weights plan the same up to rounding,
    and a run stored before the option existed resumes only in the layout it used."""
    cfg = small_cfg()
    samples = small_samples(2)
    tc = TrainConfig(steps=2, batch_size=2, warmup_steps=0, ema_ramp=1.0, checkpoint_every=1)
    trainer = Trainer(cfg, tc, samples, tmp_path)
    convs = [m.weight for m in trainer.model.modules() if isinstance(m, torch.nn.Conv2d) and m.weight.shape[2:] != (1, 1)]
    assert convs and all(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    trainer.run(progress=False, stop_at=1)
    fast = trainer.model.eval()
    plain = type(fast)(cfg).eval()
    plain.load_state_dict({k: v.contiguous() for k, v in fast.state_dict().items()})
    x = {k: torch.from_numpy(np.asarray(v)) for k, v in make_inputs(cfg, batch=1, seed=7).items()}
    with torch.no_grad():
        a, b = fast(**x), plain(**x)
    for name in ("prior_trajectory", "final_trajectory", "bev_future"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-4, atol=1e-5)

    blob = torch.load(str(tmp_path / "last.pt"), weights_only=True)
    identity = json.loads(blob["identity"])
    del identity["train_config"]["channels_last"]  # as stored before the option existed
    blob["identity"] = json.dumps(identity)
    torch.save(blob, tmp_path / "last.pt")
    with pytest.raises(ResumeMismatchError, match=r"channels_last: False -> True"):
        Trainer(cfg, tc, samples, tmp_path)
    resumed = Trainer(cfg, replace(tc, channels_last=False), samples, tmp_path)
    assert resumed.state.step == 1


def test_ema_update_formula():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = EMA(model, decay=0.9, ramp=2.0, updates=0)
    before = {k: v.clone() for k, v in ema.model.state_dict().items()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.train()(torch.randn(4, 3))  # moves BN running stats and num_batches_tracked
    ema.update(model)
    d = 0.9 * (1 - np.exp(-1 / 2.0))
    assert ema.current_decay() == pytest.approx(d)
    for key, value in ema.model.state_dict().items():
        src = model.state_dict()[key]
        if value.dtype.is_floating_point:
            assert torch.allclose(value, d * before[key] + (1 - d) * src, atol=1e-6), key
        else:
            assert torch.equal(value, src), key


class TickingClock:
    """A clock that advances a fixed amount on every reading."""

    def __init__(self, tick: float = 0.25):
        self.now, self.tick = 0.0, tick

    def __call__(self) -> float:
        self.now += self.tick
        return self.now


def test_resume_gives_the_same_result_as_not_stopping(tmp_path):
    cfg = small_cfg()
    samples = small_samples(3)
    val = small_samples(2)
    tc = TrainConfig(steps=4, batch_size=2, warmup_steps=1, checkpoint_every=100, ema_ramp=1.0, eval_every=1, eval_samples=0)
    straight = Trainer(cfg, tc, samples, tmp_path / "a", val_samples=val, clock=TickingClock())
    straight.run(progress=False)
    paused = Trainer(cfg, tc, samples, tmp_path / "b", val_samples=val, clock=TickingClock())
    paused.run(progress=False, stop_at=2)
    first = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert first["finished"] is False and first["steps"] == 2
    lines: list[str] = []
    resumed = Trainer(cfg, tc, samples, tmp_path / "b", val_samples=val, clock=TickingClock(), log=lines.append)
    assert resumed.state.step == 2 and resumed.resumed_from == 2
    resumed.run(progress=True)
    assert lines[0] == f"resuming {tmp_path / 'b'} at step 2/4"
    for (k, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), k
    for (k, a), (_, b) in zip(straight.ema.model.state_dict().items(), resumed.ema.model.state_dict().items()):
        assert torch.equal(a, b), k
    assert [r["total"] for r in straight.state.history] == [r["total"] for r in resumed.state.history]
    # the evaluation curve of the resumed run is the uninterrupted one's, step for step
    assert [r["step"] for r in resumed.state.evals] == [1, 2, 3, 4]
    assert straight.state.evals == resumed.state.evals
    logged = [json.loads(line) for line in (tmp_path / "b" / "eval_log.jsonl").read_text().splitlines()]
    assert logged == resumed.state.evals
    header = (tmp_path / "b" / "eval_log.csv").read_text().splitlines()[0].split(",")
    assert {"step", "final_l2_avg_uniad", "prior_l2_avg_uniad", "final_collision_avg_vad"} <= set(header)
    # the compute of both invocations adds up in the summary
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["steps"] == 4 and summary["samples_seen"] == 8 and summary["last_invocation"]["steps"] == 2
    assert summary["last_invocation"]["resumed_from_step"] == 2
    assert summary["finished"] is True and summary["last_invocation"]["seconds"] > 0
    assert summary["seconds"] == pytest.approx(first["seconds"] + summary["last_invocation"]["seconds"])


def test_a_run_directory_with_another_configuration_is_refused_or_started_over(tmp_path):
    cfg = small_cfg()
    samples = small_samples(2)
    tc = TrainConfig(steps=3, batch_size=2, warmup_steps=0, ema_ramp=1.0)
    Trainer(cfg, tc, samples, tmp_path).run(progress=False, stop_at=1)
    with pytest.raises(ResumeMismatchError, match=r"train_config\.lr: 0\.001 -> 0\.0005.*--fresh"):
        Trainer(cfg, TrainConfig(steps=3, batch_size=2, warmup_steps=0, ema_ramp=1.0, lr=5e-4), samples, tmp_path)
    with pytest.raises(ResumeMismatchError, match=r"model_config\.flags\.residual_refinement: False -> True"):
        Trainer(cfg.replace(flags__residual_refinement=True), tc, samples, tmp_path)
    with pytest.raises(ResumeMismatchError, match=r"samples: 2 -> 3"):
        Trainer(cfg, tc, small_samples(3), tmp_path)
    # settings that only change how a run is watched do not make it another run
    watched = Trainer(cfg, TrainConfig(steps=3, batch_size=2, warmup_steps=0, ema_ramp=1.0, log_every=1, checkpoint_every=7), samples, tmp_path)
    assert watched.state.step == 1
    fresh = Trainer(cfg, TrainConfig(steps=3, batch_size=2, warmup_steps=0, ema_ramp=1.0, lr=5e-4), samples, tmp_path, fresh=True)
    assert fresh.state.step == 0 and fresh.resumed_from is None and not (tmp_path / "log.jsonl").exists()


def test_progress_line_states_rates_elapsed_and_eta():
    row = {"total": 1.2345, "plan": 0.4561, "plan_prior": 0.4322, "depth": 0.3011, "future": 0.0}
    line = progress_line(step=120, total=600, done=20, elapsed_s=40.0, batch_size=8, row=row)
    assert line == (
        "step 120/600 (20.0 %) | 0.50 steps/s | 4.0 samples/s | elapsed 40s | ETA 16m 00s"
        " | loss 1.234 (plan 0.456, prior 0.432, depth 0.301, future 0.000)"
    )
    assert progress_line(1, 10, 0, 0.0, 8, row).split(" | ")[4] == "ETA -"
    assert format_duration(3723) == "1h 02m 03s" and format_duration(65) == "1m 05s"


def test_progress_lines_every_n_steps_and_the_compute_summary(tmp_path):
    cfg = small_cfg()
    lines: list[str] = []
    tc = TrainConfig(steps=3, batch_size=2, warmup_steps=0, ema_ramp=1.0, log_every=2)
    Trainer(cfg, tc, small_samples(2), tmp_path, clock=TickingClock(0.5), log=lines.append).run(progress=True)
    steps = [int(re.match(r"step (\d+)/3 \(", line).group(1)) for line in lines]
    assert steps == [2, 3]  # every log_every steps and at the last one
    for line in lines:
        assert re.fullmatch(r"step \d+/3 \([\d.]+ %\) \| [\d.]+ steps/s \| [\d.]+ samples/s \| elapsed \S+ \| ETA \S+ \| loss .*", line)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["batch_size"] == 2 and summary["samples_seen"] == 6
    assert summary["epochs"] == pytest.approx(3.0)
    assert summary["minutes"] == pytest.approx(summary["seconds"] / 60, abs=0.01)
    assert summary["steps_per_s"] == pytest.approx(3 / summary["seconds"])
    assert summary["machine"]["cpu_count"] == os.cpu_count() and summary["machine"]["torch"] == torch.__version__
    assert summary["last_invocation"]["resumed_from_step"] is None and summary["evaluations"] == 0


def test_future_supervision_adds_a_bev_loss(tmp_path):
    cfg = small_cfg().replace(flags__future_supervision=True)
    samples = small_samples(2)
    for s in samples:
        s["next_images"] = s["images"][0]
        s["next_ego_to_global"] = s["ego_to_global"][0]
        s["next_valid"] = np.bool_(True)
    trainer = Trainer(cfg, TrainConfig(steps=3, batch_size=2, warmup_steps=0), samples, tmp_path)
    trainer.run(progress=False)
    assert all(r["future"] > 0 for r in trainer.state.history) and len(trainer.state.history) == 3
    assert all(np.isfinite(r["total"]) for r in trainer.state.history)


def test_a_warm_start_begins_from_the_checkpoint_and_refuses_another_model(tmp_path):
    """``TrainConfig.init``: the run's first step starts from the given weights (its first loss is
    the checkpoint's, not a fresh network's), a checkpoint of another model is refused by name,
    and the run resumes after the file moves (the identity holds the weights' hash)."""
    from model.checkpoint import save_checkpoint
    from model.network import ResWorld
    from model.train import InitMismatchError

    cfg = small_cfg()
    samples = small_samples(2)
    base = TrainConfig(steps=4, batch_size=2, warmup_steps=0, ema_ramp=1.0, checkpoint_every=2, seed=3)
    first = Trainer(cfg, base, samples, tmp_path / "first")
    first.run(progress=False)
    start = tmp_path / "start.safetensors"
    (tmp_path / "first" / "model.safetensors").replace(start)

    tc = replace(base, init=str(start), seed=5)
    warm = Trainer(cfg, tc, samples, tmp_path / "warm")
    _, loaded = load_checkpoint(start)
    for key, value in loaded.state_dict().items():
        assert torch.equal(warm.model.state_dict()[key], value), key
    fresh = Trainer(cfg, replace(base, seed=5), samples, tmp_path / "fresh")
    assert not all(torch.equal(fresh.model.state_dict()[k], v) for k, v in loaded.state_dict().items())
    warm.run(progress=False, stop_at=2)
    moved = tmp_path / "moved.safetensors"
    start.replace(moved)
    resumed = Trainer(cfg, replace(tc, init=str(moved)), samples, tmp_path / "warm")
    assert resumed.resumed_from == 2
    other = save_checkpoint(ResWorld(cfg.replace(flags__ego_status=not cfg.flags.ego_status)), tmp_path / "other.safetensors")
    with pytest.raises(InitMismatchError, match="flags.ego_status"):
        Trainer(cfg, replace(base, init=str(other)), samples, tmp_path / "other")


def test_train_command_refuses_a_missing_warm_start_checkpoint(tmp_path, capsys):
    from model import cli_train
    import argparse

    parser = argparse.ArgumentParser()
    cli_train.add_arguments(parser)
    data = tmp_path / "data"
    from resworld_data.world import RenderConfig, write_dataset

    write_dataset(data, 1, 0, frames_per_scene=4, render=RenderConfig(height=32, width=64))
    args = parser.parse_args(["--data", str(data), "--out", str(tmp_path / "run"), "--init", str(tmp_path / "absent.safetensors"),
                              "--no-eval", "--steps", "1"])
    assert cli_train.run(args) == 2
    assert "absent.safetensors does not exist" in capsys.readouterr().err
