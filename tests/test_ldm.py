"""The latent diffusion model: the UNet, learning a toy conditional latent distribution, classifier-free
guidance, and the LightningModule over a frozen VAE (latent scale, checkpoint, generate)."""

from __future__ import annotations

import hashlib
import shutil

import lightning as L
import numpy as np
import pytest
import torch
from conftest import TINY_T5, TINY_UNET

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.data import LatentDataModule, PolicyDataModule
from lightning_pdiff.diffusion import DDPMScheduler
from lightning_pdiff.models.ldm import (
    Condition,
    ConditionalUNet,
    LatentDiffusion,
    LatentDiffusionModule,
    MapLinear,
    MeasureConditioner,
    SamplingUNet,
)
from lightning_pdiff.models.protocols import GeneratedPolicies, PolicyGenerator
from lightning_pdiff.models.vae import VAEModule
from lightning_pdiff.testing.fixtures import make_archive


def _trainer(max_steps: int) -> L.Trainer:
    return L.Trainer(
        max_steps=max_steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=1,
        deterministic=True,
    )


# ---------------------------------------------------------------------------------------------- the network
def test_unet_shapes_paper_sizes_and_mask():
    unet = ConditionalUNet()  # paper sizes on the (4, 4, 4) latent
    assert sum(p.numel() for p in unet.parameters()) == 4_024_964
    assert isinstance(unet.mid_in.in_layers[2], MapLinear)  # the 1x1 level is dense
    x, t = torch.randn(3, 4, 4, 4), torch.tensor([0, 10, 599])
    tokens = torch.randn(3, 5, 256)
    full = Condition(tokens, torch.ones(3, 5, dtype=torch.bool))
    # Zero-initialised output layer: an untrained network predicts zero noise.
    assert torch.equal(unet(x, t, full), torch.zeros_like(x))
    torch.nn.init.normal_(unet.out[-1].weight, std=0.1)
    torch.nn.init.normal_(unet.mid_attn.proj_out.weight, std=0.1)
    out = unet(x, t, full)
    assert out.shape == x.shape
    # Masked tokens are ignored whatever they hold; unmasked ones are not.
    mask = torch.tensor([[True, True, False, False, False]] * 3)
    changed = tokens.clone()
    changed[:, 2:] = 100.0
    torch.testing.assert_close(unet(x, t, Condition(tokens, mask)), unet(x, t, Condition(changed, mask)))
    assert not torch.allclose(unet(x, t, Condition(tokens, mask)), out)
    with pytest.raises(ValueError, match="cannot be halved"):
        ConditionalUNet(sample_size=4, channel_mult=(1, 2, 4, 8))
    with pytest.raises(ValueError, match="expected latents"):
        unet(torch.randn(3, 4, 8, 8), t, full)


#: sha256 of the paper-size UNet's state-dict keys and shapes, as the checkpoints trained so far hold them: the
#: sampling path reads these parameters and must not change the layout.
PAPER_UNET_STATE_LAYOUT = "a45c50530522c74abe83602ff78bc73ec0af713d5069c3401721fbf04fd3449b"


def _randomised(unet: ConditionalUNet, seed: int = 0) -> ConditionalUNet:
    """Every parameter random (the zero-initialised output layers too), so that every path carries signal."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in unet.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.1 if p.dim() > 1 else 0.5))
    return unet.eval()


@pytest.mark.parametrize(
    "config",
    [
        {},  # paper sizes: 3x3 convs at 4x4, dense layers at 2x2 and 1x1
        TINY_UNET,
        # an 8x8 latent: convs on two levels, a 2x2 middle (self-attention over 4 positions), 2 blocks per level
        dict(sample_size=8, model_channels=16, norm_groups=8, num_heads=2, d_cond=16, num_res_blocks=2),
        # a 2x2 latent with 3 channels: dense input and output layers, two transformer blocks
        dict(sample_size=2, in_channels=3, model_channels=16, channel_mult=(1, 2), norm_groups=4, d_cond=16,
             transformer_depth=2),
        # the condition in the time embedding: a per-row embedding at every step
        dict(condition_embedding=True),
        dict(TINY_UNET, condition_embedding=True),
    ],
)
@pytest.mark.parametrize("num_tokens", [1, 3])
def test_sampling_unet_computes_the_module_forward(config, num_tokens):
    unet = _randomised(ConditionalUNet(**config))
    g = torch.Generator().manual_seed(1)
    d_cond, b = unet.mid_attn.blocks[0].cross_attn.to_kv.in_features, 5
    mask = torch.ones(b, num_tokens, dtype=torch.bool)
    mask[:2, 1:] = False  # padded rows (text conditions of different lengths)
    cond = Condition(torch.randn(b, num_tokens, d_cond, generator=g), mask)
    x = torch.randn(b, unet.in_channels, unet.sample_size, unet.sample_size, generator=g)
    fast = SamplingUNet(unet, cond, [594, 300, 300, 0])  # a repeated step is one entry
    with torch.no_grad():
        for t in (594, 300, 0):
            expected = unet(x, torch.tensor([t]), cond)
            assert expected.abs().max() > 0.1
            torch.testing.assert_close(fast(x, t), expected, atol=2e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="expected latents"):
        fast(x[:2], 0)
    with pytest.raises(ValueError, match="timestep 6 is not one"):
        fast(x, 6)
    with pytest.raises(ValueError, match="eval mode"):
        SamplingUNet(ConditionalUNet(**config, dropout=0.1).train(), cond, [0])


def test_condition_embedding_carries_the_condition_to_every_resblock():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 4, 4, 4, generator=g)
    conds = [Condition(torch.randn(4, 1, 16, generator=g), torch.ones(4, 1, dtype=torch.bool)) for _ in range(2)]
    for flag in (False, True):
        unet = _randomised(ConditionalUNet(**TINY_UNET, condition_embedding=flag))
        with torch.no_grad():
            unet.mid_attn.blocks[0].cross_attn.to_out.weight.zero_()  # cut the cross-attention path
            unet.mid_attn.blocks[0].cross_attn.to_out.bias.zero_()
            a, b = (unet(x, torch.tensor([100]), c) for c in conds)
        # The paper's UNet sees the condition only through cross-attention; the option adds a second path.
        assert torch.equal(a, b) != flag
    assert "cond_embed.weight" not in ConditionalUNet(**TINY_UNET).state_dict()


def test_a_state_dict_saved_before_loads_and_samples_the_same(tmp_path):
    layout = "\n".join(f"{k}:{tuple(v.shape)}" for k, v in ConditionalUNet().state_dict().items())
    assert hashlib.sha256(layout.encode()).hexdigest() == PAPER_UNET_STATE_LAYOUT
    trained = _randomised(ConditionalUNet(**TINY_UNET))
    torch.save(trained.state_dict(), tmp_path / "unet.pt")
    loaded = ConditionalUNet(**TINY_UNET)
    loaded.load_state_dict(torch.load(tmp_path / "unet.pt", weights_only=True))  # strict: same keys and shapes
    model = LatentDiffusion(loaded.eval(), MeasureConditioner(2, d_cond=16, hidden=16), DDPMScheduler(600))
    measures = torch.rand(6, 2, generator=torch.Generator().manual_seed(0))
    fast = model.sample(measures, (4, 4, 4), num_steps=20, generator=torch.Generator().manual_seed(2))
    plain = model.sample(measures, (4, 4, 4), num_steps=20, generator=torch.Generator().manual_seed(2), fast=False)
    assert fast.abs().max() > 0.5
    torch.testing.assert_close(fast, plain, atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------------------------------------- toy problem
def _toy_latents(measures: torch.Tensor) -> torch.Tensor:
    """A fixed smooth map from 2-D measures to (4, 4, 4) latents."""
    g = torch.Generator().manual_seed(0)
    w, b = torch.randn(64, 2, generator=g) * 1.5, torch.randn(64, generator=g) * 0.5
    return (torch.tanh(measures @ w.T + b) * 1.5).view(-1, 4, 4, 4)


def _train_toy(cond_dropout: float, steps: int) -> tuple[LatentDiffusion, torch.Tensor]:
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    train_m = torch.rand(512, 2, generator=g)
    z = _toy_latents(train_m)
    scale = 1.0 / z.std()
    model = LatentDiffusion(
        ConditionalUNet(4, 4, model_channels=8, channel_mult=(1, 2), num_heads=2, d_cond=32, norm_groups=4),
        MeasureConditioner(2, d_cond=32, hidden=64),
        # Clean-sample prediction learns this toy in a few hundred steps; epsilon prediction (the paper's) needs
        # far longer before its high-noise outputs are accurate enough for DDIM.
        DDPMScheduler(200, "cosine", prediction_type="sample"),
        cond_dropout=cond_dropout,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, fused=True)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps, pct_start=0.1)
    model.train()
    for _ in range(steps):
        idx = torch.randint(0, len(train_m), (64,), generator=g)
        loss = model.loss(z[idx] * scale, train_m[idx], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    return model, scale


@pytest.fixture(scope="module")
def toy_model() -> tuple[LatentDiffusion, torch.Tensor]:
    return _train_toy(cond_dropout=0.2, steps=300)


def test_ldm_learns_a_toy_conditional_latent_distribution(toy_model):
    model, scale = toy_model
    held_out = torch.rand(32, 2, generator=torch.Generator().manual_seed(99))
    truth = _toy_latents(held_out)
    sample = model.sample(held_out, (4, 4, 4), num_steps=50, generator=torch.Generator().manual_seed(0)) / scale
    rmse = (sample - truth).pow(2).mean().sqrt().item()
    spread = (truth - _toy_latents(torch.rand(512, 2, generator=torch.Generator().manual_seed(1))).mean(0))
    spread_rms = spread.pow(2).mean().sqrt().item()
    # Measured: RMSE 0.11 on held-out conditions, against an RMS spread of 0.44 across conditions.
    assert rmse < 0.25 and rmse < spread_rms / 2


def test_guidance_uses_the_trained_null_condition(toy_model):
    model, scale = toy_model
    assert model.null_condition_trained
    one = torch.rand(1, 2, generator=torch.Generator().manual_seed(7)).expand(32, 2)

    def draws(scale_: float) -> torch.Tensor:
        return model.sample(one, (4, 4, 4), scale_, 30, generator=torch.Generator().manual_seed(3)) / scale

    # Guidance 0 is the unconditional model: it learned the spread of all latents; the condition pins them down
    # (measured RMS spread over 32 seeds: 0.34 unconditional, 0.05 conditional, 0.02 with guidance 3).
    spread = {s: draws(s).std(0).pow(2).mean().sqrt().item() for s in (0.0, 1.0)}
    assert spread[0.0] > 0.15 and spread[1.0] < spread[0.0] / 3
    assert not torch.allclose(draws(3.0), draws(1.0), atol=1e-3)


@pytest.mark.parametrize("guidance_scale, eta", [(1.0, 0.0), (3.0, 0.0), (1.0, 1.0)])
def test_fast_sampling_gives_the_samples_of_the_plain_path(toy_model, guidance_scale, eta):
    model, _ = toy_model
    measures = torch.rand(16, 2, generator=torch.Generator().manual_seed(5))

    def run(fast: bool) -> torch.Tensor:
        gen = torch.Generator().manual_seed(11)
        return model.sample(measures, (4, 4, 4), guidance_scale, 40, eta, generator=gen, fast=fast)

    fast, plain = run(True), run(False)
    assert plain.abs().max() > 0.5
    torch.testing.assert_close(fast, plain, atol=1e-4, rtol=1e-4)


def test_guidance_is_refused_when_the_null_condition_was_never_trained():
    model, _ = _train_toy(cond_dropout=0.0, steps=3)
    assert int(model.null_condition_updates) == 0
    with pytest.raises(RuntimeError, match="null condition"):
        model.sample(torch.rand(2, 2), (4, 4, 4), guidance_scale=2.0, num_steps=5)
    # Without guidance it samples, and the same generator seed gives the same latents.
    a = model.sample(torch.rand(2, 2, generator=torch.Generator().manual_seed(0)), (4, 4, 4), 1.0, 5,
                     generator=torch.Generator().manual_seed(1))
    b = model.sample(torch.rand(2, 2, generator=torch.Generator().manual_seed(0)), (4, 4, 4), 1.0, 5,
                     generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)


# ---------------------------------------------------------------------------------------------- LightningModule
@pytest.fixture(scope="module")
def ldm_data(tmp_path_factory):
    """A tiny labelled archive and a VAE checkpoint trained on it for a few steps."""
    d = tmp_path_factory.mktemp("ldm")
    spec = PolicySpec(obs_dim=5, action_dim=2, hidden_sizes=(16, 16))
    archive = make_archive(48, spec=spec, grid_dims=(10, 10), seed=0, labels=True)
    archive_path = save_archive(archive, d / "a.safetensors")
    vae = VAEModule.from_spec(spec, ghn_hidden=8, encoder_hidden=16, encoder_channels=4)
    trainer = _trainer(3)
    trainer.fit(vae, PolicyDataModule(str(archive_path), batch_size=16))
    trainer.save_checkpoint(d / "vae.ckpt")
    return archive_path, d / "vae.ckpt"


@pytest.fixture(scope="module")
def fitted_ldm(ldm_data, tmp_path_factory):
    archive_path, vae_ckpt = ldm_data
    # A private copy of the VAE file, deleted below: the LDM checkpoint must not need it.
    d = tmp_path_factory.mktemp("ldm_fit")
    own_vae = shutil.copy(vae_ckpt, d / "vae_copy.ckpt")
    model = LatentDiffusionModule(str(own_vae), measure_dim=2, measure_hidden=16, num_train_steps=100, **TINY_UNET)
    dm = LatentDataModule(str(archive_path), batch_size=16)
    trainer = _trainer(12)
    trainer.fit(model, dm)
    trainer.save_checkpoint(d / "ldm.ckpt")
    (d / "vae_copy.ckpt").unlink()
    return model, dm, d / "ldm.ckpt"


def test_vae_stays_frozen_and_latent_scale_covers_the_whole_training_split(fitted_ldm, ldm_data):
    model, dm, _ = fitted_ldm
    original = VAEModule.load_from_checkpoint(ldm_data[1], map_location="cpu").vae
    for (name, a), b in zip(original.state_dict().items(), model.vae.state_dict().values()):
        assert torch.equal(a, b), name  # weights and BatchNorm statistics untouched
    assert all(not p.requires_grad for p in model.vae.parameters())
    rows = np.sort(dm.train_indices)
    a = dm.archive
    with torch.no_grad():
        mean, _ = original.encode(
            *(torch.from_numpy(np.asarray(x[rows], dtype=np.float32)) for x in (a.params, a.obs_mean, a.obs_var))
        )
    expected = 1.0 / mean.double().std(unbiased=False).item()
    assert model.latent_scale.item() == pytest.approx(expected, rel=1e-5)
    assert len(rows) == 43  # every training elite, not one batch of 16


def test_checkpoint_generates_the_same_policies_without_the_vae_file(fitted_ldm):
    model, dm, ckpt = fitted_ldm
    loaded = LatentDiffusionModule.load_from_checkpoint(ckpt, map_location="cpu")
    assert loaded.latent_scale.item() == model.latent_scale.item()
    assert int(loaded.diffusion.null_condition_updates) == int(model.diffusion.null_condition_updates) > 0
    measures = torch.tensor(dm.archive.measures[:5])
    a = model.generate(measures=measures, num_steps=10, seed=3)
    b = loaded.generate(measures=measures, num_steps=10, seed=3)
    assert isinstance(a, GeneratedPolicies) and isinstance(loaded, PolicyGenerator)
    assert a.params.shape == (5, dm.policy_spec.num_params) and a.obs_mean.shape == a.obs_var.shape == (5, 5)
    assert torch.equal(a.params, b.params) and torch.equal(a.obs_var, b.obs_var)
    assert bool((a.obs_var >= 0).all())
    c = model.generate(measures=measures, num_steps=10, seed=4)
    assert not torch.allclose(a.params, c.params)
    # Guidance runs (the null condition was trained) and changes the result.
    g = model.generate(measures=measures, num_steps=10, seed=3, guidance_scale=3.0)
    assert not torch.allclose(g.params, a.params)
    with pytest.raises(ValueError, match="conditioned on measures"):
        model.generate(texts=["walk"])
    # The rollout callback's entry point gives the same policies as generate() for the same seed.
    params, _, obs_var = model.make_policies({"measures": measures}, seed=3)
    assert torch.equal(params, model.generate(measures=measures, seed=3).params) and obs_var.shape == (5, 5)


def test_per_batch_encoding_matches_the_cache(fitted_ldm, ldm_data):
    model, dm, _ = fitted_ldm
    per_batch = LatentDiffusionModule(str(ldm_data[1]), cache_latents=False, measure_hidden=16, **TINY_UNET)
    per_batch.latent_scale.copy_(model.latent_scale)
    batch = next(iter(dm.train_dataloader()))
    torch.testing.assert_close(per_batch.batch_latents(batch), model.batch_latents(batch), atol=1e-6, rtol=1e-5)


def test_cached_latents_need_no_policies_in_the_batches(fitted_ldm, ldm_data):
    model, dm, _ = fitted_ldm
    lean = LatentDataModule(str(ldm_data[0]), batch_size=16, load_policies=False)
    for with_policies, without in zip(dm.val_dataloader(), lean.val_dataloader()):
        assert "params" not in without
        torch.testing.assert_close(model.batch_latents(without), model.batch_latents(with_policies))
    per_batch = LatentDiffusionModule(str(ldm_data[1]), cache_latents=False, measure_hidden=16, **TINY_UNET)
    with pytest.raises(ValueError, match="load_policies: true"):
        per_batch.prepare_latents(lean)


def test_text_conditioned_module_trains_its_encoder_with_its_own_learning_rate(ldm_data):
    archive_path, vae_ckpt = ldm_data
    model = LatentDiffusionModule(
        str(vae_ckpt), conditioning="text", text_encoder_config=TINY_T5, text_lr=5e-4, num_train_steps=50, **TINY_UNET
    )
    before = {k: v.clone() for k, v in model.conditioner.encoder.state_dict().items()}
    trainer = _trainer(3)
    trainer.fit(model, LatentDataModule(str(archive_path), batch_size=16, use_labels=True))
    groups = trainer.optimizers[0].param_groups
    # Each group starts at its own rate (the default cosine schedule then decays both by the same factor).
    assert [g["initial_lr"] for g in groups] == [1e-3, 5e-4]
    assert groups[0]["lr"] / groups[1]["lr"] == pytest.approx(2.0)
    after = model.conditioner.encoder.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # fine-tuned end to end
    out = model.generate(texts=["walk", "hop on one foot"], num_steps=5)
    assert out.params.shape == (2, model.policy_spec.num_params)
    with pytest.raises(ValueError, match="conditioned on text"):
        model.generate(measures=torch.rand(2, 2))


#: LDMs on the default three-level UNet (its middle map is 1x1), and the parameters each holds fixed because no step
#: can give them a gradient: the queries of attention over one key (and the cross-attention's pre-norm, which then
#: only shapes those queries), and a null token that is never swapped in.
MEASURES = dict(measure_dim=2, measure_hidden=16)
TEXT = dict(conditioning="text", text_encoder_config=TINY_T5)
ONE_KEY = {"mid_attn.blocks.0.self_attn.to_q.weight"}
ONE_TOKEN = ONE_KEY | {f"mid_attn.blocks.0.{n}" for n in ("cross_attn.to_q.weight", "norm2.weight", "norm2.bias")}
FIXED_PARAMETERS = {
    "measures": (MEASURES, {"diffusion.unet." + n for n in ONE_TOKEN}),
    "measures_no_dropout": ({**MEASURES, "cond_dropout": 0.0},
                            {"diffusion.unet." + n for n in ONE_TOKEN} | {"diffusion.conditioner.null_token"}),
    "text": (TEXT, {"diffusion.unet." + n for n in ONE_KEY}),
    "text_frozen": ({**TEXT, "text_lr": 0.0}, {"diffusion.unet." + n for n in ONE_KEY}),
}


@pytest.mark.parametrize("kind", list(FIXED_PARAMETERS))
def test_every_trainable_parameter_gets_a_gradient_in_every_step(ldm_data, kind):
    """What DDP needs without ``find_unused_parameters``. The fixed parameters change no output, and the optimizer
    still lists them (a resume matches optimizer states to parameters by position)."""
    archive_path, vae_ckpt = ldm_data
    kwargs, expected = FIXED_PARAMETERS[kind]
    model = LatentDiffusionModule(str(vae_ckpt), num_train_steps=100, lr_schedule="constant", **kwargs,
                                  **{**TINY_UNET, "channel_mult": (1, 2, 4)})
    elsewhere = {"vae."} | ({"diffusion.conditioner.encoder."} if kind == "text_frozen" else set())
    fixed = {n for n, p in model.named_parameters() if not p.requires_grad and not n.startswith(tuple(elsewhere))}
    assert fixed == expected
    _randomised(model.unet)
    model.train()
    g = torch.Generator().manual_seed(0)
    z = torch.randn(4, *model.latent_shape, generator=g)
    conditions = ["walk", "run fast", "hop", "walk"] if "text" in kind else torch.rand(4, 2, generator=g)
    for seed in range(3):  # batches with and without a dropped condition
        model.zero_grad()
        model.diffusion.loss(z, conditions, generator=torch.Generator().manual_seed(seed)).backward()
        assert [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None] == []
    model.eval()  # no dropout in the text encoder, whose random numbers do not come from the generator
    with torch.no_grad():
        before = model.diffusion.loss(z, conditions, generator=torch.Generator().manual_seed(0))
        for name, p in model.named_parameters():
            if name in fixed:
                p.normal_()
        assert torch.equal(model.diffusion.loss(z, conditions, generator=torch.Generator().manual_seed(0)), before)
    optimizer = model.configure_optimizers()
    optimizer = optimizer["optimizer"] if isinstance(optimizer, dict) else optimizer
    listed = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert all(id(p) in listed for n, p in model.named_parameters() if n in fixed)


def test_fourier_measure_encoder_and_cosine_schedule_train_and_reload(ldm_data, tmp_path):
    archive_path, vae_ckpt = ldm_data
    model = LatentDiffusionModule(
        str(vae_ckpt), measure_hidden=16, measure_fourier_features=8, num_train_steps=50,
        lr_schedule="cosine", lr_final_fraction=0.1, **TINY_UNET,
    )
    trainer = _trainer(6)
    trainer.fit(model, LatentDataModule(str(archive_path), batch_size=16))
    # Six steps of six: the rate has come down to its final share.
    assert trainer.optimizers[0].param_groups[0]["lr"] == pytest.approx(1e-4)
    trainer.save_checkpoint(tmp_path / "ldm.ckpt")
    loaded = LatentDiffusionModule.load_from_checkpoint(tmp_path / "ldm.ckpt", map_location="cpu")
    assert torch.equal(loaded.conditioner.frequencies, model.conditioner.frequencies)
    measures = torch.rand(3, 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(
        loaded.generate(measures=measures, num_steps=5).params, model.generate(measures=measures, num_steps=5).params
    )


def test_dpm_solver_sampler_is_the_default_and_ddim_an_option(tiny_models):
    """``sampler="dpm_solver"`` (the module default) samples deterministically and differs from DDIM, which the
    ``sampler`` hyperparameter makes the default instead; DDIM's eta has no meaning for DPM-Solver."""
    from lightning_pdiff.models.loading import load_model

    model = load_model(tiny_models["ldm"]).model
    measures = torch.tensor([[0.2, 0.8], [0.5, 0.5], [0.9, 0.1]])
    dpm = model.sample_latents(measures=measures, num_steps=5, sampler="dpm_solver", seed=3)
    again = model.sample_latents(measures=measures, num_steps=5, sampler="dpm_solver", seed=3)
    ddim = model.sample_latents(measures=measures, num_steps=5, sampler="ddim", seed=3)
    assert torch.isfinite(dpm).all() and torch.equal(dpm, again) and not torch.allclose(dpm, ddim)
    assert model.hparams.sampler == "dpm_solver"
    assert torch.equal(model.sample_latents(measures=measures, num_steps=5, seed=3), dpm)
    model.hparams.sampler = "ddim"
    assert torch.equal(model.sample_latents(measures=measures, num_steps=5, seed=3), ddim)
    with pytest.raises(ValueError, match="deterministic"):
        model.sample_latents(measures=measures, num_steps=5, sampler="dpm_solver", eta=0.5, seed=3)
    with pytest.raises(ValueError, match="unknown sampler"):
        model.sample_latents(measures=measures, num_steps=5, sampler="euler", seed=3)


def test_generate_takes_the_sampling_settings_as_keywords_only(fitted_ldm):
    model, dm, _ = fitted_ldm
    measures = torch.tensor(dm.archive.measures[:2])
    with pytest.raises(TypeError):
        model.generate(measures, None, 1.0, 5)  # guidance and steps by position: refused
    with pytest.raises(TypeError):
        model.sample_latents(measures, None, 1.0, 5)
    a = model.generate(measures, num_steps=5, sampler="ddim", eta=0.0, seed=1)
    z = model.sample_latents(measures, num_steps=5, sampler="ddim", eta=0.0, seed=1)
    torch.testing.assert_close(a.params, model.vae.decode(z)[0])


def test_a_checkpoint_from_before_the_recipe_defaults_rebuilds_as_it_was_trained(ldm_data, tmp_path):
    """A checkpoint written before ``condition_embedding``, ``measure_fourier_features`` and ``sampler`` existed
    (trained, then, with the paper's settings) rebuilds with those settings, not today's defaults."""
    from lightning_pdiff.models.ldm.lightning_module import PAPER_SETTINGS

    model = LatentDiffusionModule(str(ldm_data[1]), measure_dim=2, measure_hidden=16, num_train_steps=100,
                                  **PAPER_SETTINGS, **TINY_UNET)
    model.latent_scale.fill_(1.0)
    hparams = {k: v for k, v in model.hparams.items() if k not in PAPER_SETTINGS}
    rebuilt = LatentDiffusionModule(**LatentDiffusionModule.checkpoint_arguments(hparams))
    rebuilt.load_state_dict(model.state_dict())  # strict: the same layers
    assert {k: rebuilt.hparams[k] for k in PAPER_SETTINGS} == PAPER_SETTINGS
    measures = torch.rand(3, 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(rebuilt.generate(measures, seed=2).params, model.generate(measures, seed=2).params)
    # A checkpoint that records them keeps its own values.
    assert LatentDiffusionModule.checkpoint_arguments(dict(model.hparams)) == dict(model.hparams)


def test_a_checkpoint_older_than_the_measured_defaults_loads_with_what_it_was_trained_with(tiny_models, tmp_path):
    """A checkpoint written before an argument of PAPER_SETTINGS existed records no value for it; it was trained
    with the old (paper) default, so that is what load_model must rebuild, not today's measured default."""
    from lightning_pdiff.models.ldm.lightning_module import PAPER_SETTINGS
    from lightning_pdiff.models.loading import load_model

    ckpt = torch.load(tiny_models["ldm"], map_location="cpu", weights_only=True)
    hp = {k: v for k, v in ckpt["hyper_parameters"].items() if not k.startswith("_")}
    old = LatentDiffusionModule(**{**hp, **PAPER_SETTINGS})
    state = old.state_dict()  # the trained tensors where shapes agree (the VAE, the latent scale, ...)
    state.update({k: v for k, v in ckpt["state_dict"].items() if k in state and v.shape == state[k].shape})
    old.load_state_dict(state)
    ckpt["state_dict"] = state
    ckpt["hyper_parameters"] = {k: v for k, v in ckpt["hyper_parameters"].items() if k not in PAPER_SETTINGS}
    path = tmp_path / "old.ckpt"
    torch.save(ckpt, path)
    model = load_model(path).model
    for key, value in PAPER_SETTINGS.items():
        assert model.hparams[key] == value, key
    assert all(torch.equal(model.state_dict()[k], v) for k, v in old.state_dict().items() if torch.is_tensor(v))
