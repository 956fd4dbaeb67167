"""DataModules: batches, deterministic split, normalisation statistics of the training split."""

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import ArchiveError
from lightning_pdiff.data import LatentDataModule, ParamStats, PolicyDataModule, load_labels_json, save_labels_json


def test_policy_batches_and_split(archive_files, small_archive):
    dm = PolicyDataModule(str(archive_files["native"]), batch_size=8, val_fraction=0.25, split_seed=3)
    dm.setup("fit")
    assert len(dm.val_indices) == 10 and len(dm.train_indices) == 30
    assert not set(dm.val_indices) & set(dm.train_indices)
    batch = next(iter(dm.train_dataloader()))
    assert batch["params"].shape == (8, small_archive.spec.num_params)
    assert batch["obs_mean"].shape == batch["obs_var"].shape == (8, 17)
    rows = batch["index"].numpy()
    np.testing.assert_array_equal(batch["params"].numpy(), small_archive.params[rows])
    assert set(rows) <= set(dm.train_indices)
    assert dm.policy_spec == small_archive.spec


def test_split_is_deterministic_and_seeded(archive_files):
    a = PolicyDataModule(str(archive_files["native"]), split_seed=0)
    b = PolicyDataModule(str(archive_files["native"]), split_seed=0)
    c = PolicyDataModule(str(archive_files["native"]), split_seed=1)
    np.testing.assert_array_equal(a.val_indices, b.val_indices)
    assert not np.array_equal(a.val_indices, c.val_indices)


def test_param_stats_are_from_the_training_split(archive_files, small_archive):
    dm = PolicyDataModule(str(archive_files["native"]), val_fraction=0.2)
    stats = dm.param_stats
    train = small_archive.params[dm.train_indices].astype(np.float64)
    np.testing.assert_allclose(stats.mean.numpy(), train.mean(0), rtol=1e-5, atol=1e-7)
    std = train.std(0)
    np.testing.assert_allclose(stats.std.numpy(), np.where(std < 1e-6, 1.0, std), rtol=1e-4, atol=1e-7)
    assert torch.all(stats.std > 0)


def test_param_stats_constant_column_gets_unit_std():
    p = np.ones((5, 3), np.float32)
    p[:, 1] = np.arange(5)
    s = ParamStats.compute(p, np.arange(5))
    assert s.std[0] == 1.0 and s.std[1] == pytest.approx(np.arange(5).std())


def test_latent_batches_carry_measures_and_labels(archive_files, small_archive):
    dm = LatentDataModule(str(archive_files["native"]), batch_size=4, use_labels=True)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    assert batch["measures"].shape == (4, 2)
    rows = batch["index"].tolist()
    assert batch["label"] == [small_archive.labels[i] for i in rows]


def test_labels_json_round_trip_and_errors(tmp_path, archive_files, small_archive):
    path = tmp_path / "labels.json"
    save_labels_json([f"label {i}" for i in range(len(small_archive))], path)
    dm = LatentDataModule(str(archive_files["csv"]), grid_dims=[10, 10], labels_path=str(path), use_labels=True)
    assert dm.archive.labels[3] == "label 3"
    path.write_text('{"0": "only one"}')
    with pytest.raises(ArchiveError, match="labels.json: no label for"):
        load_labels_json(path, len(small_archive))
    with pytest.raises(ArchiveError, match="no text labels"):
        LatentDataModule(str(archive_files["csv"]), grid_dims=[10, 10], use_labels=True)


def test_global_batch_is_divided_across_processes(archive_files):
    class FakeTrainer:
        world_size = 4

    dm = PolicyDataModule(str(archive_files["native"]), batch_size=8)
    dm.trainer = FakeTrainer()
    dm.setup("fit")
    assert dm.train_dataloader().batch_size == 2
    dm = PolicyDataModule(str(archive_files["native"]), batch_size=6)
    dm.trainer = FakeTrainer()
    with pytest.raises(ValueError, match="not divisible"):
        dm.setup("fit")


def test_latent_batches_can_leave_the_policies_out(archive_files):
    """With cached latents the LDM needs no policy from a batch: ``load_policies=False`` never reads one."""

    class Unread:
        def __getitem__(self, index):
            raise AssertionError(f"policy {index} was read")

    dm = LatentDataModule(str(archive_files["native"]), batch_size=4, use_labels=True, load_policies=False)
    dm.setup("fit")
    dm.archive.params = Unread()
    batch = next(iter(dm.train_dataloader()))
    assert {"params", "obs_mean", "obs_var"}.isdisjoint(batch)
    assert batch["measures"].shape == (4, 2) and len(batch["label"]) == 4 and batch["index"].shape == (4,)
