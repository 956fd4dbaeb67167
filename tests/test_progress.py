"""A fit whose stdout is not a terminal prints plain progress lines (lightning_pdiff.cli.progress)."""

from __future__ import annotations

import io
import types

import torch

from lightning_pdiff.cli import progress
from lightning_pdiff.cli.progress import PlainProgress, wants_plain_progress


def _trainer(epoch: int, step: int, metrics: dict) -> types.SimpleNamespace:
    return types.SimpleNamespace(current_epoch=epoch, global_step=step, max_epochs=10, callback_metrics=metrics,
                                 is_global_zero=True)


def test_lines_come_every_n_epochs_and_min_seconds_whichever_is_rarer(monkeypatch):
    clock = {"t": 0.0}
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock["t"])
    out = io.StringIO()
    cb = PlainProgress(every_n_epochs=2, min_seconds=30, stream=out)
    metrics = {"train/loss": torch.tensor(0.25), "train/loss_step": torch.tensor(0.3),
               "train/loss_epoch": torch.tensor(0.25), "val/loss": torch.tensor(0.5), "rollout/qd_ratio": torch.tensor(0.9),
               "rollout/qd_score": torch.tensor(1e6), "lr-Adam": torch.tensor(1e-3)}
    cb.on_train_start(_trainer(0, 0, metrics), None)
    printed = []
    for epoch in range(10):
        clock["t"] += 10.0  # 10 s an epoch: 30 s pass every 3 epochs, so the seconds are the rarer condition
        before = out.getvalue().count("\n")
        cb.on_train_epoch_end(_trainer(epoch, (epoch + 1) * 13, metrics), None)
        if out.getvalue().count("\n") > before:
            printed.append(epoch)
    assert printed == [2, 5, 8, 9]  # every 30 s, and the last epoch
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("fit started: epoch 0, step 0, 10 epochs")
    assert lines[1].startswith("epoch 3/10  step 39  1.3 steps/s")  # 39 steps in 30 s
    assert "train/loss 0.25" in lines[1] and "val/loss 0.5" in lines[1] and "rollout/qd_ratio 0.9" in lines[1]
    assert "qd_score" not in lines[1] and "lr-Adam" not in lines[1] and "_step" not in lines[1] and "_epoch" not in lines[1]


def test_only_rank_zero_prints():
    out = io.StringIO()
    cb = PlainProgress(every_n_epochs=1, min_seconds=0, stream=out)
    t = _trainer(0, 5, {})
    t.is_global_zero = False
    cb.on_train_start(t, None)
    cb.on_train_epoch_end(t, None)
    assert out.getvalue() == ""


def test_a_file_is_not_a_terminal(tmp_path):
    with open(tmp_path / "log", "w") as f:
        assert wants_plain_progress(f)
    assert wants_plain_progress(io.StringIO())
