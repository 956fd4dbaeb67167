"""`pdiff quickstart` runs the quickstart configs end to end (epochs cut down; everything else as shipped)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from lightning_pdiff.cli.main import main

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def shrunk(name: str, tmp: Path) -> Path:
    """The shipped quickstart config with 1 epoch of 2 batches, rollouts at that epoch, outputs under ``tmp``."""
    cfg = yaml.safe_load((ROOT / "conf" / "quickstart" / f"{name}.yaml").read_text())
    # The run folder decides where the logs (tmp/NAME/version_0) and checkpoints (tmp/NAME/checkpoints) go.
    cfg["trainer"].update(max_epochs=1, limit_train_batches=2, limit_val_batches=1, default_root_dir=str(tmp / name))
    cfg["rollout"].update(every_n_epochs=1, n_regions=8)  # the checkpoints follow the rollout cadence
    cfg["data"]["init_args"]["archive_path"] = str(ROOT / "data" / "walker2d_me_25x25.safetensors")
    out = tmp / f"{name}.yaml"
    out.write_text(yaml.safe_dump(cfg))
    return out


def test_quickstart_trains_both_models_and_reports(tmp_path, capsys):
    code = main(["quickstart", "--vae-config", str(shrunk("vae", tmp_path)), "--ldm-config", str(shrunk("ldm", tmp_path))])
    assert code == 0
    out = capsys.readouterr().out
    assert "reward_ratio" in out and "mean_error_in_measure" in out and "tensorboard --logdir" in out
    # stdout is not a terminal here (captured), as in `pdiff quickstart > log`: plain progress lines, one fit each,
    # with the losses and the rollout metrics, before the final summary.
    progress, _, final = out.partition("quickstart finished")
    assert progress.count("fit started: epoch 0") == 2 and final
    lines = [ln for ln in progress.splitlines() if ln.startswith("epoch 1/1  step 2  ")]
    assert len(lines) == 2 and all("loss" in ln and "rollout/reward_ratio" in ln for ln in lines), progress
    summary = json.loads((tmp_path / "summary.json").read_text())
    for model in ("vae", "ldm"):
        s = summary[model]
        assert Path(s["checkpoint"]).exists()
        assert 0.0 < s["reward_ratio"] < 2.0 and 0.0 <= s["measure_js_divergence"] <= 0.6932

    # The CLI-trained LDM checkpoint loads on its own and generates (a nested VAE load once corrupted its hparams).
    import torch

    from lightning_pdiff.models.ldm import LatentDiffusionModule

    ldm = LatentDiffusionModule.load_from_checkpoint(summary["ldm"]["checkpoint"], map_location="cpu")
    out = ldm.generate(measures=torch.tensor([[0.2, 0.8], [0.5, 0.5]]), num_steps=5, seed=0)
    assert out.params.shape == (2, 19_596) and torch.isfinite(out.params).all()
