"""Training: loss goes down, checkpoints load, EMA is right, resume is exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint
from model.config import get_config
from model.train import EMA, TrainConfig, Trainer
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


def test_resume_gives_the_same_result_as_not_stopping(tmp_path):
    cfg = small_cfg()
    samples = small_samples(3)
    tc = TrainConfig(steps=4, batch_size=2, warmup_steps=1, checkpoint_every=100, ema_ramp=1.0)
    straight = Trainer(cfg, tc, samples, tmp_path / "a")
    straight.run(progress=False)
    paused = Trainer(cfg, tc, samples, tmp_path / "b")
    paused.run(progress=False, stop_at=2)
    resumed = Trainer(cfg, tc, samples, tmp_path / "b")
    assert resumed.state.step == 2
    resumed.run(progress=False)
    for (k, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), k
    for (k, a), (_, b) in zip(straight.ema.model.state_dict().items(), resumed.ema.model.state_dict().items()):
        assert torch.equal(a, b), k
    assert [r["total"] for r in straight.state.history] == [r["total"] for r in resumed.state.history]


def test_future_supervision_adds_a_bev_loss(tmp_path):
    cfg = small_cfg().replace(flags__future_supervision=True)
    samples = small_samples(2)
    for s in samples:
        s["next_images"] = s["images"][0]
        s["next_ego_to_global"] = s["ego_to_global"][0]
        s["next_valid"] = np.bool_(True)
    trainer = Trainer(cfg, TrainConfig(steps=1, batch_size=2, warmup_steps=0), samples, tmp_path)
    trainer.run(progress=False)
    assert trainer.state.history[0]["future"] > 0
