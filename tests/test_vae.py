"""Policy VAE: shapes on real policy specs, batching, the loss terms, training on a tiny archive, checkpoints."""

from __future__ import annotations

import dataclasses
import math

import lightning as L
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lightning_pdiff.archive import Archive, PolicySpec, save_archive
from lightning_pdiff.data import PolicyDataModule
from lightning_pdiff.models.compression import compression_ratio, count_parameters
from lightning_pdiff.models.protocols import PolicySource
from lightning_pdiff.models.vae import PolicyVAE, VAELoss, VAEModule
from lightning_pdiff.models.vae.loss import policy_actions, sample_states
from lightning_pdiff.models.vae.torch_model import MatrixEncoder, obs_log_std
from lightning_pdiff.testing.fixtures import make_archive

TINY = PolicySpec(obs_dim=5, action_dim=2, hidden_sizes=(16, 16))
#: Small networks for the tiny spec (the test trains in seconds on 2 cores): GHN16, not the default GHN32.
TINY_KW = dict(encoder_channels=8, lr=3e-3, ghn_hidden=16)
#: Stated reconstruction quality on the tiny archive's training elites (relative action error).
MAX_TRAIN_REL_ERROR = 0.15

REAL_SPECS = {
    "walker2d": PolicySpec(17, 6),
    "humanoid": PolicySpec(244, 17),  # current Brax
    "humanoid_ppga": PolicySpec(227, 17),  # the paper's archives
}


def manifold_archive(n: int = 64, spec: PolicySpec = TINY, seed: int = 0, k: int = 4, spread: float = 0.3) -> Archive:
    """Elites on a low-dimensional manifold, as QD archives are thought to be (the elite hypervolume).

    Four PPGA-initialised parents (the fixture with no noise), each moved along ``k`` shared random directions
    with per-elite coefficients; every tensor moves by about ``spread`` of its mean magnitude, so the actions of
    elites differ (the fixture's own i.i.d. noise would swamp the 0.01-gain output layer).
    """
    base = make_archive(n, spec, grid_dims=(20, 20), seed=seed, perturb=0.0)
    rng = np.random.default_rng(seed)
    params = base.params.copy()
    dirs = rng.standard_normal((k, spec.num_params)).astype(np.float32)
    for t in spec.tensors:
        dirs[:, t.start : t.stop] *= spread * (np.abs(params[:, t.start : t.stop]).mean() + 1e-3)
    coefs = rng.uniform(-1, 1, (n, k)).astype(np.float32)
    return dataclasses.replace(base, params=params + coefs @ dirs)


def random_batch(spec: PolicySpec, b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "params": 0.1 * torch.randn(b, spec.num_params, generator=g),
        "obs_mean": torch.randn(b, spec.obs_dim, generator=g),
        "obs_var": torch.rand(b, spec.obs_dim, generator=g) + 0.1,
    }


def relative_action_error(spec: PolicySpec, batch: dict[str, torch.Tensor], decoded, rows=slice(None)) -> float:
    """``||a_decoded - a_original|| / ||a_original||`` on 256 states per policy from its own normaliser."""
    params, om, ov = batch["params"][rows], batch["obs_mean"][rows], batch["obs_var"][rows]
    states = sample_states(om, ov, 256, torch.Generator().manual_seed(1))
    original = policy_actions(spec, params, om, ov, states)
    p, m, v = (x[rows] for x in decoded)
    return float((policy_actions(spec, p, m, v, states) - original).norm() / original.norm())


def quiet_trainer(**kw) -> L.Trainer:
    defaults = dict(
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
        accelerator="cpu",
        devices=1,
    )
    return L.Trainer(**{**defaults, **kw})


# ------------------------------------------------------------------------------------------------ shapes
@pytest.mark.parametrize("name", sorted(REAL_SPECS))
def test_shapes_and_units_on_real_specs(name):
    spec = REAL_SPECS[name]
    torch.manual_seed(0)
    module = VAEModule.from_spec(spec, ghn_hidden=16)
    assert module.policy_spec == spec and module.latent_shape == (4, 4, 4)
    batch = random_batch(spec, 3)
    mean, logvar = module.encode(batch["params"], batch["obs_mean"], batch["obs_var"])
    assert mean.shape == logvar.shape == (3, 4, 4, 4)
    assert module.encode(batch["params"])[0].shape == (3, 4, 4, 4)  # normaliser omitted: the archive average

    params, obs_mean, obs_var = module.decode(mean)
    assert params.shape == (3, spec.num_params)
    assert obs_mean.shape == obs_var.shape == (3, spec.obs_dim)
    assert torch.all(obs_var >= 0) and torch.isfinite(params).all()
    # The decoded vector is a valid PPGA-layout policy: it runs.
    assert spec.actions(params, torch.randn(3, 4, spec.obs_dim)).shape == (3, 4, spec.action_dim)

    # Decoder size: code_dim (8 * 16) numbers per policy parameter plus small heads, nothing sized by 128.
    dec = module.decoder_num_params()
    assert 128 * spec.num_params < dec < 128 * spec.num_params * 1.1
    terms = module.compute_losses(batch)
    assert all(v.ndim == 0 and torch.isfinite(v) for v in terms.as_dict().values())


def test_architecture_is_generic_over_specs():
    for spec in (PolicySpec(8, 3, (32,), has_logstd=False), PolicySpec(9, 4, (24, 40, 12), activation="relu")):
        vae = PolicyVAE(spec, latent_shape=(2, 4, 4), ghn_hidden=8, encoder_channels=4)
        params, obs_mean, obs_var = vae.decode(torch.randn(5, 2, 4, 4))
        assert params.shape == (5, spec.num_params) and obs_mean.shape == (5, spec.obs_dim)
        assert vae.encode(params, obs_mean, obs_var)[0].shape == (5, 2, 4, 4)


@pytest.mark.parametrize("shape", [(128, 17), (128, 128), (6, 128), (37, 21)])
def test_the_encoders_patch_gemm_is_its_patch_convolution(shape):
    """The matrix encoder cuts each matrix into patches and multiplies: the same outputs and gradients as the
    strided convolution of its weights over the zero-padded matrix (37 x 21 needs padding on both sides)."""
    torch.manual_seed(0)
    enc = MatrixEncoder(shape, 64, channels=8)
    w = torch.randn(5, *shape, requires_grad=True)
    by_conv = F.conv2d(F.pad(w.unsqueeze(1), enc.pad), enc.patch.weight, enc.patch.bias, stride=enc.patch.stride)
    by_gemm = enc.patchify(w)
    torch.testing.assert_close(by_gemm, by_conv, rtol=1e-5, atol=1e-5)
    g = torch.randn_like(by_conv)
    grads_conv = torch.autograd.grad(by_conv, (w, enc.patch.weight, enc.patch.bias), g)
    grads_gemm = torch.autograd.grad(by_gemm, (w, enc.patch.weight, enc.patch.bias), g)
    for a, b in zip(grads_gemm, grads_conv):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("normalize", [True, False])
def test_decode_is_batched_and_the_inference_path_matches_autograd(normalize):
    spec = REAL_SPECS["walker2d"]
    torch.manual_seed(0)
    vae = PolicyVAE(spec, normalize=normalize)
    g = torch.Generator().manual_seed(0)
    vae.normalizer.fit(
        torch.randn(spec.num_params, generator=g), torch.rand(spec.num_params, generator=g) + 0.5,
        torch.randn(20, spec.obs_dim, generator=g), torch.rand(20, spec.obs_dim, generator=g),
    )
    z = torch.randn(6, 4, 4, 4, generator=g)
    with_grad = vae.decode(z)
    with torch.inference_mode():
        fast = vae.decode(z)
        one_by_one = [vae.decode(z[i : i + 1]) for i in range(6)]
    for a, b in zip(with_grad, fast):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    for i, single in enumerate(one_by_one):  # no policy's output depends on the others in its batch
        for a, b in zip(fast, single):
            torch.testing.assert_close(a[i : i + 1], b, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------ loss
def test_loss_terms_match_hand_computation():
    spec = TINY
    vae = PolicyVAE(spec, encoder_channels=4)
    batch = random_batch(spec, 4)
    out = vae(batch["params"], batch["obs_mean"], batch["obs_var"], sample=False)
    loss = VAELoss(spec, kl_coef=0.5, functional_weight=2.0)
    decoded = vae.normalizer.denormalize(out.params_n)
    terms = loss(out, batch["params"], decoded, batch["obs_mean"], batch["obs_var"])

    diff = out.params_n - out.target_n
    recon = sum(diff[:, t.start : t.stop].square().mean() for t in spec.tensors)
    torch.testing.assert_close(terms.recon, recon)
    ls = obs_log_std(batch["obs_var"])
    obs = ((out.obs_mean - batch["obs_mean"]) / torch.exp(ls)).square().mean() + (out.obs_log_std - ls).square().mean()
    torch.testing.assert_close(terms.obs, obs)
    kl = 0.5 * (out.latent_mean.square() + out.latent_logvar.exp() - 1 - out.latent_logvar).sum(1).mean()
    torch.testing.assert_close(terms.kl, kl)
    torch.testing.assert_close(terms.loss, recon + obs + 0.5 * kl + 2.0 * terms.functional)
    torch.testing.assert_close(terms.action_rel_error, terms.functional.sqrt())

    # A perfect reconstruction has zero reconstruction, normaliser and action error.
    perfect = dataclasses.replace(
        out, params_n=out.target_n, obs_mean=batch["obs_mean"], obs_log_std=obs_log_std(batch["obs_var"])
    )
    zero = loss(perfect, batch["params"], batch["params"], batch["obs_mean"], batch["obs_var"])
    assert zero.recon == 0 and zero.obs == 0 and zero.functional < 1e-10  # var -> log-std -> var rounds


def test_functional_term_has_gradients_in_decoder_and_obs_decoder():
    spec = TINY
    torch.manual_seed(0)
    module = VAEModule.from_spec(spec, functional_weight=1.0, **TINY_KW)
    module.compute_losses(random_batch(spec, 8)).functional.backward()
    hyper, obs_dec = module.vae.decoder.hypernet, module.vae.decoder.obs_decoder
    bias_dicts = [d for (_, t), d in zip(hyper.vector_nodes, hyper.vector_dict) if t.kind == "bias"]
    for p in (*hyper.tile_dict, *bias_dicts, hyper.tile_embed, obs_dec.net[-1].weight):
        assert p.grad is not None and p.grad.abs().sum() > 0
    # Mean actions do not depend on the log-std, so the action loss leaves its decoder alone.
    logstd_dict = [d for (_, t), d in zip(hyper.vector_nodes, hyper.vector_dict) if t.kind == "logstd"][0]
    assert logstd_dict.grad is None or logstd_dict.grad.abs().sum() == 0
    enc = module.vae.encoder.to_latent.weight
    assert enc.grad is not None and enc.grad.abs().sum() > 0  # through the reparameterised sample

    # With weight 0 the term is still computed (for logging) but adds no gradient.
    module = VAEModule.from_spec(spec, functional_weight=0.0, **TINY_KW)
    terms = module.compute_losses(random_batch(spec, 8))
    assert terms.functional > 0 and not terms.functional.requires_grad


# ------------------------------------------------------------------------------------------------ training
@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models train fastest on one thread, and a second thread stalls on every op when the CPU is shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_thread):
    """A VAE trained on the tiny manifold archive for 300 steps (a few seconds)."""
    d = tmp_path_factory.mktemp("vae")
    archive = manifold_archive()
    path = save_archive(archive, d / "tiny.safetensors")
    L.seed_everything(0, verbose=False)
    dm = PolicyDataModule(str(path), batch_size=32, val_fraction=0.1)
    # The constant rate the stated quality was measured with (the default decays along a cosine).
    module = VAEModule.from_spec(TINY, normalize=True, lr_schedule="constant", **TINY_KW)
    trainer = quiet_trainer(max_steps=300, limit_val_batches=1, num_sanity_val_steps=0)
    trainer.fit(module, dm)
    return module.eval(), dm, trainer, archive, d


def test_training_reconstructs_actions_far_better_than_the_mean_policy(trained):
    module, dm, _, archive, _ = trained
    batch = {
        "params": torch.from_numpy(archive.params),
        "obs_mean": torch.from_numpy(archive.obs_mean),
        "obs_var": torch.from_numpy(archive.obs_var),
    }
    assert isinstance(module, PolicySource)
    with torch.no_grad():
        decoded = module.reconstruct(batch)
    for a, b in zip(decoded, module.make_policies(batch, seed=0)):  # what the rollout callback evaluates
        assert torch.equal(a, b)
    mean_params = batch["params"].mean(0, keepdim=True).expand_as(batch["params"])
    mean_policy = (mean_params, batch["obs_mean"], batch["obs_var"])
    train, val = dm.train_indices, dm.val_indices
    err = relative_action_error(TINY, batch, decoded, train)
    mean_err = relative_action_error(TINY, batch, mean_policy, train)
    assert mean_err > 0.9  # the archive is diverse: its mean policy acts differently from every elite
    assert err < MAX_TRAIN_REL_ERROR and err < 0.15 * mean_err, (err, mean_err)
    # Held-out elites (never trained on) are reconstructed better than by the mean policy too.
    assert relative_action_error(TINY, batch, decoded, val) < 0.8 * relative_action_error(TINY, batch, mean_policy, val)
    # The decoded normalisers match the originals (mean error in units of the original std).
    _, obs_mean, obs_var = decoded
    mean_shift = ((obs_mean - batch["obs_mean"]) / batch["obs_var"].sqrt())[train].abs().mean()
    assert mean_shift < 0.2
    assert (obs_var / batch["obs_var"]).log()[train].abs().mean() < 0.2


def test_every_term_is_logged_for_train_and_val(trained):
    _, _, trainer, _, _ = trained
    logged = set(trainer.callback_metrics)
    for stage in ("train", "val"):
        for term in ("loss", "recon", "obs", "kl", "functional", "action_rel_error"):
            assert f"{stage}/{term}" in logged, (stage, term, sorted(logged))


def test_setup_stores_the_training_split_statistics(trained):
    module, dm, *_ = trained
    norm = module.vae.normalizer
    assert norm.is_fitted
    torch.testing.assert_close(norm.param_mean, dm.param_stats.mean)
    torch.testing.assert_close(norm.param_std, dm.param_stats.std)
    train_means = torch.from_numpy(dm.archive.obs_mean[np.sort(dm.train_indices)])
    torch.testing.assert_close(norm.obs_mean_center, train_means.mean(0))


def test_checkpoint_restores_identical_decoder_and_statistics(trained, tmp_path):
    module, dm, trainer, _, _ = trained
    ckpt = tmp_path / "vae.ckpt"
    trainer.save_checkpoint(ckpt)
    restored = VAEModule.load_from_checkpoint(ckpt).eval()
    assert restored.policy_spec == TINY and restored.hparams.encoder_channels == 8
    for name, buf in module.vae.normalizer.named_buffers():
        assert torch.equal(buf, getattr(restored.vae.normalizer, name)), name
    z = torch.randn(5, 4, 4, 4, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        for a, b in zip(module.decode(z), restored.decode(z)):
            assert torch.equal(a, b)

    # Restored statistics are kept, not refetched from whatever data the module meets next.
    other = save_archive(make_archive(40, TINY, grid_dims=(10, 10), seed=5), tmp_path / "other.safetensors")
    quiet_trainer(max_epochs=1).validate(restored, PolicyDataModule(str(other), batch_size=8), verbose=False)
    assert torch.equal(restored.vae.normalizer.param_mean, module.vae.normalizer.param_mean)


def test_init_weights_starts_from_a_trained_vae_with_a_fresh_optimiser(trained, tmp_path):
    from lightning_pdiff.models.checkpoints import CheckpointError
    from lightning_pdiff.models.loading import load_model

    module, dm, trainer, _, _ = trained
    ckpt = tmp_path / "start.ckpt"
    trainer.save_checkpoint(ckpt)
    tuned = VAEModule.from_spec(TINY, normalize=True, functional_weight=10.0, init_weights=str(ckpt), **TINY_KW)
    for (name, a), b in zip(module.state_dict().items(), tuned.state_dict().values()):
        assert torch.equal(a, b), name  # weights and normalisation statistics
    # It trains (the statistics are kept, not refitted), and its checkpoints load without the starting file.
    t = quiet_trainer(max_steps=3, limit_val_batches=1, num_sanity_val_steps=0)
    t.fit(tuned, dm)
    assert t.global_step == 3  # the optimiser and the step count start afresh
    assert torch.equal(tuned.vae.normalizer.param_mean, module.vae.normalizer.param_mean)
    out = tmp_path / "tuned.ckpt"
    t.save_checkpoint(out)
    ckpt.unlink()
    assert load_model(out).model.hparams.functional_weight == 10.0

    other = dict(TINY_KW, ghn_hidden=TINY_KW.get("ghn_hidden", 8) * 2)
    trainer.save_checkpoint(ckpt)
    with pytest.raises(CheckpointError, match=r"start\.ckpt: init_weights does not fit"):
        VAEModule.from_spec(TINY, normalize=True, init_weights=str(ckpt), **other)


def test_without_archive_normalisation_parameters_stay_in_archive_units(trained):
    _, dm, *_ = trained
    module = VAEModule.from_spec(TINY, normalize=False, **TINY_KW)
    quiet_trainer(fast_dev_run=1).fit(module, dm)
    norm = module.vae.normalizer
    assert norm.is_fitted and torch.all(norm.param_mean == 0) and torch.all(norm.param_std == 1)
    x = torch.randn(3, TINY.num_params)
    assert torch.equal(norm.normalize(x), x) and torch.equal(norm.denormalize(x), x)
    assert not torch.all(norm.obs_mean_center == 0)  # the obs normalisers are still centred


def test_normalize_without_statistics_is_refused():
    module = VAEModule.from_spec(TINY, normalize=True, **TINY_KW)
    loader = torch.utils.data.DataLoader([{k: v[0] for k, v in random_batch(TINY, 1).items()}] * 4, batch_size=2)
    with pytest.raises(RuntimeError, match="statistics"):
        quiet_trainer(fast_dev_run=1).fit(module, train_dataloaders=loader)


def test_module_builds_from_a_yaml_config():
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_class_arguments(VAEModule, "model")
    cfg = parser.parse_string(
        "model:\n  obs_dim: 17\n  action_dim: 6\n  hidden_sizes: [64, 64]\n  ghn_hidden: 8\n  normalize: false\n"
    )
    module = parser.instantiate_classes(cfg).model
    assert isinstance(module, VAEModule)
    assert module.policy_spec == PolicySpec(17, 6, (64, 64))
    assert module.vae.decoder.hypernet.code_dim == 64


# ------------------------------------------------------------------------------------------------ compression
def test_compression_ratio_by_hand():
    spec = REAL_SPECS["walker2d"]
    c = compression_ratio(decoder_params=1_000_000, num_policies=2_500, spec=spec)
    assert c.archive_params == 2_500 * 19_596
    assert c.ratio == pytest.approx(2_500 * 19_596 / 1_000_000) and c.model_fraction == pytest.approx(1 / c.ratio)
    with_unet = compression_ratio(1_000_000, 2_500, spec, diffusion_params=9_000_000, include_obs_normalizer=True)
    assert with_unet.ratio == pytest.approx(2_500 * (19_596 + 34) / 10_000_000)
    with pytest.raises(ValueError):
        compression_ratio(0, 10, spec)
    vae = PolicyVAE(TINY, encoder_channels=4)
    assert count_parameters(vae.decoder) + count_parameters(vae.encoder) == count_parameters(vae)
    assert math.isfinite(compression_ratio(count_parameters(vae.decoder), 64, TINY).ratio)


def test_cosine_schedule_decays_the_rate_over_the_epochs(tmp_path):
    path = save_archive(manifold_archive(32), tmp_path / "tiny.safetensors")
    module = VAEModule.from_spec(TINY, lr_schedule="cosine", lr_warmup_steps=1, lr_final_fraction=0.2, **TINY_KW)
    trainer = quiet_trainer(max_epochs=2, limit_val_batches=1, num_sanity_val_steps=0)
    trainer.fit(module, PolicyDataModule(str(path), batch_size=8, val_fraction=0.25))  # 3 steps per epoch
    assert trainer.global_step == 6
    assert trainer.optimizers[0].param_groups[0]["lr"] == pytest.approx(0.2 * TINY_KW["lr"])
