"""The paper replica (``conf/paper/``): the research code's networks, built as options of ours.

Parameter counts are pinned to the research code's (``SumeetBatra/diffusion_models``: ``algorithm/train.py``'s
``ConditionalUNet``, ``autoencoders/policy/hypernet.py``'s encoder, ``MLP_GHN`` decoder and obs-normaliser
decoder, measured for walker2d with ``ghn_hid=16``, ``enc_fc_hid=obsnorm_hid=64``, measure_dim 2), less exactly the
parameters the replica leaves out for a stated reason; our defaults are pinned too, so the docs' side-by-side
table stays true.
"""

from __future__ import annotations

import inspect
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.data import LatentDataModule, PolicyDataModule
from lightning_pdiff.models.compression import count_parameters
from lightning_pdiff.models.ldm import RESEARCH_UNET, Condition, ConditionalUNet, LatentDiffusionModule, SamplingUNet
from lightning_pdiff.models.ldm.lightning_module import PAPER_SETTINGS as PAPER_LDM
from lightning_pdiff.models.vae import VAEModule, research, torch_model
from lightning_pdiff.models.vae.lightning_module import PAPER_SETTINGS as PAPER_VAE
from lightning_pdiff.models.vae.research import ResearchGraphHyperNetwork, research_unused_decoder_parameters
from lightning_pdiff.models.vae.torch_model import PolicyVAE, graph_nodes
from lightning_pdiff.testing.fixtures import make_archive

CONF = Path(__file__).resolve().parents[1] / "conf"
WALKER2D = PolicySpec(obs_dim=17, action_dim=6, hidden_sizes=(128, 128))
HUMANOID_PPGA = PolicySpec(obs_dim=227, action_dim=17, hidden_sizes=(128, 128))  # the paper's humanoid

# The research code's counts (walker2d, GHN16).
RESEARCH_UNET_PARAMS = 9_868_444  # including its measure MLP and its per-step loss log-variances
RESEARCH_MEASURE_MLP = 66_560  # Linear(2, 256) - SiLU - Linear(256, 256)
RESEARCH_LOGVAR = 600  # one learned loss log-variance per diffusion step (its training objective)
RESEARCH_DECODER = 4_271_096  # MLP_GHN, trainable parameters
RESEARCH_OBS_DECODER = 18_850
RESEARCH_ENCODER = 2_907_520
NULL_TOKEN = 256  # our learned null condition (classifier-free guidance), which the research code lacks


def _init_args(path: Path) -> dict:
    return dict(yaml.safe_load(path.read_text())["model"]["init_args"])


def _vae_module(env: str, spec: PolicySpec) -> VAEModule:
    return VAEModule.from_spec(spec, **_init_args(CONF / "paper" / env / "vae.yaml"))


def _ldm_module(env: str, spec: PolicySpec) -> LatentDiffusionModule:
    args = _init_args(CONF / "paper" / env / "ldm.yaml")
    args.pop("vae_checkpoint")
    vae_hparams = dict(_vae_module(env, spec).hparams)
    return LatentDiffusionModule("unused.ckpt", measure_dim=2, vae_hparams=vae_hparams, **args)


@pytest.fixture(scope="module")
def walker2d_ldm() -> LatentDiffusionModule:
    torch.manual_seed(0)
    return _ldm_module("walker2d", WALKER2D)


def test_replica_unet_has_the_research_parameter_count(walker2d_ldm):
    unet, conditioner = walker2d_ldm.unet, walker2d_ldm.conditioner
    assert count_parameters(unet) == RESEARCH_UNET_PARAMS - RESEARCH_MEASURE_MLP - RESEARCH_LOGVAR == 9_801_284
    assert count_parameters(conditioner) == RESEARCH_MEASURE_MLP + NULL_TOKEN
    assert count_parameters(ConditionalUNet(**RESEARCH_UNET)) == count_parameters(unet)
    # The research layout, block by block: two up blocks per level, no ResBlock after the transformer.
    assert [len(b) for b in unet.up_blocks] == [2, 2, 2] and unet.mid_out is None
    assert all(isinstance(m, torch.nn.Conv2d) for m in (unet.conv_in, unet.mid_in.in_layers[2], unet.out[2]))


def test_replica_decoder_and_encoder_have_the_research_parameter_counts():
    vae = _vae_module("walker2d", WALKER2D).vae
    hypernet, obs_decoder = vae.decoder.hypernet, vae.decoder.obs_decoder
    assert isinstance(hypernet, ResearchGraphHyperNetwork)
    unused = research_unused_decoder_parameters(WALKER2D, 16)
    assert unused == 3 * 16 + 128 * 12 + 12  # Embedding(3, 16), Conv2d(128, 12, 1): never used by its forward
    assert count_parameters(hypernet) + unused == RESEARCH_DECODER
    assert count_parameters(obs_decoder) == RESEARCH_OBS_DECODER
    # The encoder has one more vector MLP, for actor_logstd (the research policies had none).
    logstd_branch = (6 * 64 + 64) + 2 * (64 * 64 + 64) + 64 * 2 * 64
    assert count_parameters(vae.encoder) == RESEARCH_ENCODER + logstd_branch == 2_924_480


ENVS = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d")


def _defaults(cls: type) -> dict:
    return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
            if p.default is not inspect.Parameter.empty}


@pytest.mark.parametrize("env", ENVS)
def test_every_paper_config_spells_out_the_paper_settings_the_defaults_left(env):
    """The module defaults are the measured recipe; a replica config must not inherit it."""
    vae, ldm = (_init_args(CONF / "paper" / env / f"{m}.yaml") for m in ("vae", "ldm"))
    assert {k: vae.get(k) for k in PAPER_VAE} == PAPER_VAE
    assert {k: ldm.get(k) for k in PAPER_LDM} == PAPER_LDM
    # Each of them is a setting whose default the recipe changed.
    assert all(_defaults(VAEModule)[k] != v for k, v in PAPER_VAE.items())
    assert all(_defaults(LatentDiffusionModule)[k] != v for k, v in PAPER_LDM.items())


#: The measured recipe (docs/training.md, "The module defaults"), which the per-env configs take from the module
#: defaults: the settings the walker2d recipe configs spelled out before they became the defaults.
MEASURED_VAE = dict(latent_shape=(4, 4, 4), ghn_hidden=32, normalize=True, kl_coef=1e-6, functional_weight=0.0, lr=1e-3,
                    lr_schedule="cosine", lr_final_fraction=0.01)
MEASURED_LDM = dict(
    conditioning="measures", condition_embedding=True, measure_fourier_features=64, measure_fourier_scale=10.0,
    model_channels=64, channel_mult=(1, 2, 4), num_res_blocks=1, num_heads=4, d_cond=256, num_train_steps=600,
    beta_schedule="cosine", prediction_type="sample", cond_dropout=0.1, lr=1e-3, lr_schedule="cosine",
    lr_final_fraction=0.01, sampler="dpm_solver", num_sampling_steps=5, eta=0.0, guidance_scale=1.0,
)


@pytest.mark.parametrize("module, recipe", [(VAEModule, MEASURED_VAE), (LatentDiffusionModule, MEASURED_LDM)])
def test_the_module_defaults_are_the_measured_recipe(module, recipe):
    defaults = _defaults(module)
    assert {k: defaults[k] for k in recipe} == recipe


def test_our_layout_sizes_are_unchanged():
    # The networks' own defaults (GHN16, the condition through cross-attention only), the table in docs/training.md.
    vae = PolicyVAE(WALKER2D)
    assert count_parameters(vae.decoder) == 2_574_894
    assert count_parameters(vae.encoder) == 262_752
    assert count_parameters(ConditionalUNet()) == 4_024_964


@pytest.mark.parametrize("ghn, paper_millions", [(8, 18.3), (16, 26.8), (32, 43.7)])
def test_replica_matches_the_papers_table_3_humanoid_sizes(ghn, paper_millions):
    # Table 3 counts the research decoder plus its UNet (both with the parameters the replica leaves out).
    hypernet = ResearchGraphHyperNetwork(HUMANOID_PPGA, 64, ghn)
    decoder = count_parameters(hypernet) + research_unused_decoder_parameters(HUMANOID_PPGA, ghn)
    research = decoder + RESEARCH_UNET_PARAMS
    assert abs(research / 1e6 - paper_millions) < 0.1


def test_every_replica_parameter_gets_a_gradient(walker2d_ldm):
    """No dead parameters (DDP without find_unused_parameters needs every one used)."""
    torch.manual_seed(0)
    module = _vae_module("walker2d", WALKER2D)
    params = torch.randn(8, WALKER2D.num_params) * 0.1
    obs_mean, obs_var = torch.randn(8, 17), torch.rand(8, 17) + 0.5
    out = module.vae(params, obs_mean, obs_var)
    (out.params_n.square().mean() + out.obs_mean.square().mean() + out.obs_log_std.square().mean()
     + out.latent_mean.square().mean() + out.latent_logvar.square().mean()).backward()
    assert [n for n, p in module.vae.named_parameters() if p.grad is None or not p.grad.any()] == []

    diffusion = walker2d_ldm.diffusion.train()
    diffusion.zero_grad()
    diffusion.loss(torch.randn(8, 4, 4, 4), torch.rand(8, 2)).backward()
    missing = [n for n, p in diffusion.unet.named_parameters() if p.grad is None or not p.grad.any()]
    # Attention over a single key (self-attention on the 1x1 middle, cross-attention to the one measure token) is
    # that key's value whatever the query: these get no gradient here, and a zero one in the research code. Our
    # default UNet has the same three.
    block = "mid_attn.blocks.0."
    assert missing == [block + "self_attn.to_q.weight", block + "norm2.weight", block + "norm2.bias",
                       block + "cross_attn.to_q.weight"]


def test_research_decoder_slices_and_tiles_one_predicted_matrix():
    torch.manual_seed(0)
    # Hidden width 256 > the predicted 128 x 128 matrix (obs <= 128): the research code tiles along that side.
    spec = PolicySpec(obs_dim=17, action_dim=6, hidden_sizes=(256, 128))
    net = ResearchGraphHyperNetwork(spec, 64, hidden=8).eval()
    z = torch.randn(3, 64)
    with torch.no_grad():
        flat = net(z)
        h = net.node_states(z)
        tensors = {t.name: flat[:, t.start : t.stop].view(3, *t.shape) for t in spec.tensors}
        w0 = tensors["actor_mean.0.weight"]  # (256, 17): rows 128.. repeat rows 0..
        full = net.weight_out(net.weight_trunk(h[:, 1])).view(3, 128, 128)
        torch.testing.assert_close(w0[:, :128], full[:, :, :17])
        torch.testing.assert_close(w0[:, 128:], w0[:, :128])
        w1 = tensors["actor_mean.2.weight"]  # (128, 256): columns tile
        torch.testing.assert_close(w1[:, :, 128:], w1[:, :, :128])
        # The last bias through the class head; log-std from the input node through the bias head.
        last = net.last_bias_head(net.vector_head(h[:, 6]))[:, :6]
        torch.testing.assert_close(tensors["actor_mean.4.bias"], last)
        torch.testing.assert_close(tensors["actor_logstd"].view(3, 6), net.vector_head(h[:, 0])[:, :6])
        # Batched: each row is decoded as if alone.
        torch.testing.assert_close(net(z[1:2]), flat[1:2])
    # Its chain of nodes is the policy graph of the default decoder, without the log-std node.
    assert net.nodes == [t for t in graph_nodes(spec) if t.kind != "logstd"]


def test_replica_names_still_import_from_torch_model():
    """Configs and code written before the replica had its own file name it through torch_model."""
    names = [n for n in vars(research) if n.startswith(("Research", "research_", "RESEARCH_"))]
    assert len(names) == 7
    assert all(getattr(torch_model, n) is getattr(research, n) for n in names)


@pytest.mark.parametrize(
    "config",
    [
        {},  # paper sizes: 4x4 -> 2x2 -> 1x1
        dict(model_channels=8, channel_mult=(1, 2), norm_groups=4, num_heads=2, d_cond=16),
        # an 8x8 latent: resampling outside the dense path, two blocks per level, self-attention over 4 positions
        dict(sample_size=8, model_channels=16, norm_groups=8, num_heads=2, d_cond=16, num_res_blocks=2),
    ],
)
@pytest.mark.parametrize("num_tokens", [1, 3])
def test_sampling_path_computes_the_replica_forward(config, num_tokens):
    unet = ConditionalUNet(**config, **RESEARCH_UNET)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in unet.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.05 if p.dim() > 1 else 0.5))
    unet.eval()
    d_cond, b = unet.mid_attn.blocks[0].cross_attn.to_kv.in_features, 4
    mask = torch.ones(b, num_tokens, dtype=torch.bool)
    mask[:2, 1:] = False
    cond = Condition(torch.randn(b, num_tokens, d_cond, generator=g), mask)
    x = torch.randn(b, unet.in_channels, unet.sample_size, unet.sample_size, generator=g)
    fast = SamplingUNet(unet, cond, [599, 0])
    with torch.no_grad():
        for t in (599, 0):
            expected = unet(x, torch.tensor([t]), cond)
            assert expected.abs().max() > 0.1
            torch.testing.assert_close(fast(x, t), expected, atol=2e-5, rtol=1e-5)


def test_replica_options_are_checked():
    with pytest.raises(ValueError, match="mid_res_blocks"):
        ConditionalUNet(mid_res_blocks=3)
    with pytest.raises(ValueError, match="resample"):
        ConditionalUNet(resample="4x4")
    with pytest.raises(ValueError, match="head_hidden"):
        PolicyVAE(WALKER2D, decoder_type="research", head_hidden=32)
    with pytest.raises(ValueError, match="decoder_type"):
        PolicyVAE(WALKER2D, decoder_type="mlp")


def test_replica_vae_trains_and_the_replica_ldm_generates_from_its_checkpoint(tmp_path):
    def trainer(steps: int) -> L.Trainer:
        return L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0)

    torch.manual_seed(0)
    path = save_archive(make_archive(40, spec=WALKER2D, seed=0), tmp_path / "a.safetensors")
    vae = _vae_module("walker2d", WALKER2D)
    t = trainer(2)
    t.fit(vae, PolicyDataModule(str(path), batch_size=8))
    t.save_checkpoint(tmp_path / "vae.ckpt")
    args = _init_args(CONF / "paper" / "walker2d" / "ldm.yaml")
    args["vae_checkpoint"] = str(tmp_path / "vae.ckpt")
    ldm = LatentDiffusionModule(measure_dim=2, **args)
    assert isinstance(ldm.vae.decoder.hypernet, ResearchGraphHyperNetwork)
    t = trainer(2)
    t.fit(ldm, LatentDataModule(str(path), batch_size=8))
    t.save_checkpoint(tmp_path / "ldm.ckpt")
    loaded = LatentDiffusionModule.load_from_checkpoint(tmp_path / "ldm.ckpt")
    assert count_parameters(loaded.unet) == 9_801_284
    generated = loaded.generate(torch.rand(3, 2), num_steps=5)
    assert generated.params.shape == (3, WALKER2D.num_params) and torch.isfinite(generated.params).all()


def test_the_docs_parameter_table_quotes_these_counts(walker2d_ldm):
    """docs/training.md's walker2d columns (research code, our replica, our default) are the counts pinned above."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    lines = text[text.index("| component |"):].split("\n\n")[0].splitlines()[2:]
    rows = {cells[0].strip("* "): [c.strip("* ").split(" ")[0] for c in cells[1:4]]
            for cells in ([c.strip() for c in line.strip("|").split("|")] for line in lines)}
    replica, default = _vae_module("walker2d", WALKER2D).vae, PolicyVAE(WALKER2D)
    expected = {
        "UNet": (RESEARCH_UNET_PARAMS - RESEARCH_MEASURE_MLP - RESEARCH_LOGVAR, count_parameters(walker2d_ldm.unet),
                 count_parameters(ConditionalUNet())),
        "GHN decoder": (RESEARCH_DECODER, count_parameters(replica.decoder.hypernet),
                        count_parameters(default.decoder.hypernet)),
        "obs-normaliser decoder": (RESEARCH_OBS_DECODER, count_parameters(replica.decoder.obs_decoder),
                                   count_parameters(default.decoder.obs_decoder)),
        "encoder (training only)": (RESEARCH_ENCODER, count_parameters(replica.encoder), count_parameters(default.encoder)),
    }
    for component, counts in expected.items():
        assert rows[component] == [f"{n:,}" for n in counts], component
