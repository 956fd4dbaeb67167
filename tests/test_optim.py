"""Learning-rate schedules of the VAE and LDM modules."""

import pytest
import torch

from lightning_pdiff.models.optim import cosine_factor, with_schedule


def test_cosine_factor_warms_up_then_decays_to_the_final_fraction():
    f = [cosine_factor(s, 100, warmup_steps=10, final_fraction=0.05) for s in range(120)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:]))  # non-increasing after the warm-up
    assert f[55] == pytest.approx(0.05 + 0.95 * 0.5)  # half way: the cosine's midpoint
    assert f[100] == pytest.approx(0.05) and f[119] == pytest.approx(0.05)  # held at the end


def test_with_schedule_validates_and_returns_a_per_step_scheduler():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
    assert with_schedule(opt, "constant", float("inf")) is opt
    config = with_schedule(opt, "cosine", 4, final_fraction=0.5)
    assert config["lr_scheduler"]["interval"] == "step"
    for _ in range(4):
        opt.step()
        config["lr_scheduler"]["scheduler"].step()
    assert opt.param_groups[0]["lr"] == pytest.approx(0.05)
    with pytest.raises(ValueError, match="max_epochs or trainer.max_steps"):
        with_schedule(opt, "cosine", float("inf"))
    with pytest.raises(ValueError, match="lr_final_fraction"):
        with_schedule(opt, "cosine", 10, final_fraction=0.0)
    with pytest.raises(ValueError, match="lr_schedule"):
        with_schedule(opt, "linear", 10)  # type: ignore[arg-type]
