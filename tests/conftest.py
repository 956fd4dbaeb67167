"""Shared fixtures: small seeded archives written in every supported format."""

from __future__ import annotations

import inspect
import pickle
from pathlib import Path

import pytest

from lightning_pdiff.archive import PolicySpec, save_archive
from lightning_pdiff.testing.fixtures import make_archive, ppga_dataframe, pyribs_grid_archive


@pytest.fixture(scope="session")
def small_archive():
    """40 walker2d-shaped elites on a 10x10 grid, with labels."""
    return make_archive(40, grid_dims=(10, 10), seed=0, labels=True)


@pytest.fixture(scope="session")
def tiny_spec() -> PolicySpec:
    return PolicySpec(obs_dim=5, action_dim=2, hidden_sizes=(16, 16))


@pytest.fixture(scope="session")
def archive_files(tmp_path_factory, small_archive) -> dict[str, Path]:
    """The small archive as native, PPGA pickle, pyribs pickle and pyribs CSV files."""
    d = tmp_path_factory.mktemp("archives")
    files = {
        "native": save_archive(small_archive, d / "native.safetensors"),
        "ppga": d / "ppga.pkl",
        "pyribs": d / "pyribs.pkl",
        "csv": d / "pyribs.csv",
    }
    ppga_dataframe(small_archive).to_pickle(files["ppga"])
    ga = pyribs_grid_archive(small_archive)
    with open(files["pyribs"], "wb") as f:
        pickle.dump(ga, f)
    ga.data(return_type="pandas").to_csv(files["csv"], index=False)
    return files


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tiny test models run several times faster on one intra-op thread on a 2-core machine."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True, scope="session")
def _one_rollout_device():
    """One JAX CPU device per test process, as before the evaluations spread over one device per core: the suite's
    workers already take a core each (the two-device checks start processes of their own)."""
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", 1)
    except RuntimeError:  # JAX started already (a plugin ran it): whatever it has
        pass


@pytest.fixture(autouse=True, scope="session")
def _private_rollout_cache(tmp_path_factory):
    """The commands' rollout cache lives in the test session's temporary folder, never in the user's."""
    mp = pytest.MonkeyPatch()
    mp.setenv("PDIFF_CACHE_DIR", str(tmp_path_factory.mktemp("rollout_cache")))
    yield
    mp.undo()


# ------------------------------------------------------------------------------------ tiny trained models
#: The rollout every evaluation-command test compiles (or loads from the persistent JAX cache): the same
#: walker2d shape as tests/conf/vae_tiny.yaml, chunks of 4 policies, 2 episodes of 50 steps.
EVAL_ROLLOUT_ARGS = ("--episodes", "2", "--episode-length", "50", "--chunk-size", "4")
TINY_T5 = dict(vocab_size=384, d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4)
TINY_UNET = dict(model_channels=8, channel_mult=(1, 2), norm_groups=4, num_heads=2, d_cond=16)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory):
    """A 30-elite labelled walker2d archive ((16, 16) actors, episode length 50) with a VAE, a
    measure-conditioned LDM and a text-conditioned LDM (tiny random T5) trained on it for a few steps.

    Returns a dict of paths: ``archive``, ``vae``, ``ldm``, ``ldm_text``. The models are far from good; the tests
    that use them check the commands' wiring and outputs, not fidelity.
    """
    import lightning as L

    from lightning_pdiff.data import LatentDataModule, PolicyDataModule
    from lightning_pdiff.models.ldm import LatentDiffusionModule
    from lightning_pdiff.models.vae import VAEModule

    d = tmp_path_factory.mktemp("tiny_models")
    spec = PolicySpec(17, 6, (16, 16))
    archive = make_archive(30, spec, grid_dims=(10, 10), seed=0, episode_length=50, labels=True)
    archive_path = save_archive(archive, d / "walker2d_tiny.safetensors")

    def trainer(steps: int) -> L.Trainer:
        return L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1, deterministic=True)

    torch_seed = 0
    L.seed_everything(torch_seed, verbose=False)
    vae = VAEModule.from_spec(spec, ghn_hidden=8, encoder_hidden=16, encoder_channels=4, normalize=True, lr=1e-3)
    t = trainer(20)
    t.fit(vae, PolicyDataModule(str(archive_path), batch_size=8))
    t.save_checkpoint(d / "vae.ckpt")
    paths = {"archive": archive_path, "vae": d / "vae.ckpt"}
    for name, kwargs in (
        ("ldm", dict(conditioning="measures", measure_hidden=16)),
        ("ldm_text", dict(conditioning="text", text_encoder_config=TINY_T5)),
    ):
        ldm = LatentDiffusionModule(str(d / "vae.ckpt"), num_train_steps=100, num_sampling_steps=10, **kwargs,
                                    **TINY_UNET)
        t = trainer(10)
        t.fit(ldm, LatentDataModule(str(archive_path), batch_size=8, use_labels=kwargs["conditioning"] == "text"))
        t.save_checkpoint(d / f"{name}.ckpt")
        paths[name] = d / f"{name}.ckpt"
    return paths


@pytest.fixture
def sampler_calls(monkeypatch) -> list[tuple[int, str]]:
    """``(num_steps, sampler)`` of every :meth:`LatentDiffusion.sample` call while the test runs (the real
    sampling still happens)."""
    from lightning_pdiff.models.ldm.diffusion import LatentDiffusion

    calls: list[tuple[int, str]] = []
    original = LatentDiffusion.sample

    def spy(self, *args, **kwargs):
        bound = inspect.signature(original).bind(self, *args, **kwargs)
        bound.apply_defaults()
        calls.append((bound.arguments["num_steps"], bound.arguments["sampler"]))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(LatentDiffusion, "sample", spy)
    return calls
