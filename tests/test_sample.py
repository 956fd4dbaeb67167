"""``pdiff sample`` and :func:`lightning_pdiff.load_policy`: a sampled policy file acts like the generator."""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from lightning_pdiff.archive import normalize_obs
from lightning_pdiff.cli.main import main
from lightning_pdiff.deploy import PolicyFileError, load_policy
from lightning_pdiff.models.loading import load_model
from lightning_pdiff.models.protocols import GeneratedPolicies

MEASURES = ("0.3", "0.6")
TEXT = "walk forward quickly"
SEED = 3


def sample(tiny_models, out: Path, *extra: str, checkpoint: str = "ldm") -> int:
    ckpt = tiny_models.get(checkpoint, checkpoint)
    return main(["sample", "--checkpoint", str(ckpt), "--seed", str(SEED), "--out", str(out), *extra])


@pytest.fixture(scope="module")
def measure_policy(tiny_models, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sample") / "policy.safetensors"
    assert sample(tiny_models, out, "--measures", *MEASURES) == 0
    return out


def expected_actions(generated, obs: torch.Tensor) -> torch.Tensor:
    """The generator's policy applied as the evaluator applies it: normalise, MLP, clip."""
    from lightning_pdiff.archive import PolicySpec

    spec = PolicySpec(17, 6, (16, 16))
    normed = normalize_obs(obs[None], generated.obs_mean[:, None], generated.obs_var[:, None])
    return spec.actions(generated.params, normed)[0].clamp(-1.0, 1.0)


def random_obs(n: int = 16) -> torch.Tensor:
    return 3.0 * torch.randn(n, 17, generator=torch.Generator().manual_seed(0))


def check_reproduces(policy, generated) -> None:
    assert torch.equal(policy.flat_params(), generated.params[0])
    obs = random_obs()
    expected = expected_actions(generated, obs)
    torch.testing.assert_close(policy(obs), expected)
    torch.testing.assert_close(policy(obs[0]), expected[0])


def test_measure_policy_reproduces_the_generators_actions(tiny_models, measure_policy):
    generated = load_model(tiny_models["ldm"]).model.generate(measures=[[float(m) for m in MEASURES]], seed=SEED)
    check_reproduces(load_policy(measure_policy), generated)


def test_actions_are_clipped_like_the_env(measure_policy):
    # The tiny models' actions are ~1e-2; a scaled output layer makes them saturate.
    policy = load_policy(measure_policy)
    with torch.no_grad():
        policy.actor_mean[-1].weight.mul_(1e3)
    generated = GeneratedPolicies(policy.flat_params()[None], policy.obs_mean[None], policy.obs_var[None])
    obs = random_obs()
    expected = expected_actions(generated, obs)
    assert (expected.abs() == 1.0).any() and (expected.abs() < 1.0).any()
    torch.testing.assert_close(policy(obs), expected)


def test_policy_file_records_env_condition_and_source(tiny_models, measure_policy):
    meta = load_policy(measure_policy).metadata
    # No --env on the command line: the training archive's env.
    assert meta["env"] == {"name": "walker2d", "backend": "spring", "episode_length": 50}
    assert meta["condition"] == {"measures": [0.3, 0.6]}
    assert meta["seed"] == SEED
    assert meta["checkpoint"] == str(Path(tiny_models["ldm"]).resolve())
    assert meta["guidance_scale"] == 1.0 and meta["num_steps"] == 10


def test_text_policy_reproduces_the_generators_actions(tiny_models, tmp_path):
    out = tmp_path / "text.safetensors"
    assert sample(tiny_models, out, "--text", TEXT, checkpoint="ldm_text") == 0
    generated = load_model(tiny_models["ldm_text"]).model.generate(texts=[TEXT], seed=SEED)
    policy = load_policy(out)
    check_reproduces(policy, generated)
    assert policy.metadata["condition"] == {"text": TEXT}


def test_text_via_measures_samples_the_measure_model_at_a_labelled_elites_measures(tiny_models, tmp_path, capsys):
    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.models.ldm.label_prior import LabelMeasurePrior

    archive = load_archive(tiny_models["archive"])
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({str(i): ("hop in place" if i % 3 else "walk forward slowly") for i in range(30)}))
    out = tmp_path / "via.safetensors"
    assert sample(tiny_models, out, "--text", "walk forward slowly", "--labels", str(labels),
                  "--text-via-measures") == 0
    meta = load_policy(out).metadata
    walkers = archive.measures[[i for i in range(30) if i % 3 == 0]].tolist()
    target = meta["condition"]["measures"]
    assert any(target == pytest.approx(m) for m in walkers), target
    assert meta["condition"]["text"] == "walk forward slowly" and meta["conditioning"] == "measures"
    prior = LabelMeasurePrior(["hop in place" if i % 3 else "walk forward slowly" for i in range(30)],
                              archive.measures)
    assert target == pytest.approx(prior.sample(["walk forward slowly"], seed=SEED)[0].tolist())
    generated = load_model(tiny_models["ldm"]).model.generate(measures=[target], seed=SEED)
    check_reproduces(load_policy(out), generated)
    assert "through the label prior" in capsys.readouterr().out
    # A label no elite carries: one line, nothing written.
    missing = tmp_path / "missing.safetensors"
    assert sample(tiny_models, missing, "--text", "moonwalk", "--labels", str(labels), "--text-via-measures") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'moonwalk'" in err[0] and str(labels) in err[0]
    assert not missing.exists()


def test_load_policy_needs_neither_lightning_nor_jax(measure_policy, tmp_path):
    code = (
        "import sys, torch, lightning_pdiff\n"
        f"p = lightning_pdiff.load_policy({str(measure_policy)!r})\n"
        "print(tuple(p(torch.zeros(17)).shape))\n"
        "print(sorted(m for m in ('lightning', 'jax', 'brax') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["(6,)", "[]"]


@pytest.mark.slow
def test_render_writes_an_offline_replay_of_one_episode(tiny_models, tmp_path, capsys):
    """The page plays without a network: no script or stylesheet from elsewhere, the episode an animated image."""
    import io

    from PIL import Image

    out, page = tmp_path / "policy.safetensors", tmp_path / "episode.html"
    code = sample(tiny_models, out, "--measures", *MEASURES, "--episode-length", "50", "--render", str(page))
    assert code == 0
    printed = capsys.readouterr().out
    length = int(re.search(r"length (\d+) of 50 steps", printed).group(1))
    assert "return" in printed and 1 <= length <= 50
    html = page.read_text()
    assert "http://" not in html and "https://" not in html and "<script src" not in html
    facts = json.loads(re.search(r'<script type="application/json" id="replays">(.*?)</script>', html, re.S).group(1))
    assert facts[0]["length"] == length
    image = Image.open(io.BytesIO(base64.b64decode(re.search(r'src="data:image/webp;base64,([^"]+)"', html).group(1))))
    assert image.format == "WEBP" and image.n_frames >= 2
    assert load_policy(out).metadata["env"]["episode_length"] == 50


@pytest.mark.parametrize("which", ["missing", "garbage", "vae"])
def test_bad_checkpoint_is_a_clear_error(tiny_models, tmp_path, capsys, which):
    ckpt = {"missing": tmp_path / "nope.ckpt", "garbage": tmp_path / "junk.ckpt", "vae": tiny_models["vae"]}[which]
    if which == "garbage":
        ckpt.write_bytes(b"\x00not a checkpoint" * 10)
    out = tmp_path / "policy.safetensors"
    assert sample(tiny_models, out, "--measures", *MEASURES, checkpoint=str(ckpt)) == 2
    err = capsys.readouterr().err
    assert err.startswith("pdiff: error: ") and str(ckpt) in err
    if which == "vae":
        assert "LDM" in err
    assert not out.exists()


@pytest.mark.parametrize(
    "checkpoint, condition, problem",
    [
        ("ldm", ["--text", TEXT], "conditioned on measures"),
        ("ldm", ["--measures", "0.5"], "expects 2 measures, got 1"),
        ("ldm_text", ["--measures", *MEASURES], "conditioned on text"),
    ],
)
def test_condition_must_match_the_model(tiny_models, tmp_path, capsys, checkpoint, condition, problem):
    assert sample(tiny_models, tmp_path / "p.safetensors", *condition, checkpoint=checkpoint) == 2
    assert problem in capsys.readouterr().err


def test_measures_outside_the_archive_are_warned_about(tiny_models, tmp_path, capsys):
    assert sample(tiny_models, tmp_path / "p.safetensors", "--measures", "1.5", "0.5") == 0
    assert "measure 0 = 1.5 lies outside the archive's range [0, 1]" in capsys.readouterr().err


def test_existing_output_is_refused_and_left_untouched(tiny_models, tmp_path, capsys):
    out = tmp_path / "policy.safetensors"
    out.write_bytes(b"keep me")
    assert sample(tiny_models, out, "--measures", *MEASURES) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me"
    assert sample(tiny_models, out, "--measures", *MEASURES, "--overwrite") == 0
    load_policy(out)


def test_env_must_be_given_when_the_training_archive_is_gone(tiny_models, tmp_path, capsys):
    ckpt = torch.load(tiny_models["ldm"], weights_only=True)
    ckpt["datamodule_hyper_parameters"]["archive_path"] = str(tmp_path / "moved.safetensors")
    orphan = tmp_path / "orphan.ckpt"
    torch.save(ckpt, orphan)
    out = tmp_path / "policy.safetensors"
    assert sample(tiny_models, out, "--measures", *MEASURES, checkpoint=str(orphan)) == 2
    err = capsys.readouterr().err
    assert str(orphan) in err and "--env" in err
    assert sample(tiny_models, out, "--measures", *MEASURES, "--env", "walker2d", checkpoint=str(orphan)) == 0
    assert load_policy(out).metadata["env"] == {"name": "walker2d", "backend": "spring", "episode_length": 1000}


# ------------------------------------------------------------------------------------- broken policy files
def rewrite(src: Path, dst: Path, tensor_edit=None, header_edit=None) -> Path:
    """A copy of a policy file with its tensors and/or header changed."""
    with safe_open(str(src), framework="pt") as f:
        header = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if tensor_edit:
        tensor_edit(tensors)
    if header_edit:
        header_edit(header)
    save_file(tensors, str(dst), metadata=header)
    return dst


def _nan_weight(t: dict) -> None:
    t["actor_mean.0.weight"][0, 0] = float("nan")


def _wrong_shape(t: dict) -> None:
    t["actor_mean.2.bias"] = torch.zeros(15)


def _newer_version(h: dict) -> None:
    h["format_version"] = "2"


@pytest.mark.parametrize(
    "tensor_edit, header_edit, problem",
    [
        (_nan_weight, None, "actor_mean.0.weight has 1 non-finite values"),
        (_wrong_shape, None, "actor_mean.2.bias has shape (15,), expected (16,)"),
        (lambda t: t.pop("obs_var"), None, "missing ['obs_var']"),
        (None, _newer_version, "format version '2'"),
    ],
)
def test_broken_policy_file_is_refused(measure_policy, tmp_path, tensor_edit, header_edit, problem):
    bad = rewrite(measure_policy, tmp_path / "bad.safetensors", tensor_edit, header_edit)
    with pytest.raises(PolicyFileError, match=re.escape(problem)) as e:
        load_policy(bad)
    assert str(bad) in str(e.value)


def test_files_that_are_not_policies_are_refused(tiny_models, tmp_path):
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x13" * 64)
    with pytest.raises(PolicyFileError, match="not a readable safetensors file"):
        load_policy(garbage)
    # An archive is a safetensors file too, in another format.
    with pytest.raises(PolicyFileError, match="not a lightning_pdiff.policy file"):
        load_policy(tiny_models["archive"])
    with pytest.raises(FileNotFoundError, match="no such policy file"):
        load_policy(tmp_path / "missing.safetensors")


def test_sampling_options_reach_the_sampler_and_the_file(tiny_models, tmp_path, sampler_calls):
    out = tmp_path / "ddim.safetensors"
    assert sample(tiny_models, out, "--measures", *MEASURES, "--num-steps", "4", "--sampler", "ddim") == 0
    assert sampler_calls == [(4, "ddim")]
    meta = load_policy(out).metadata
    assert (meta["num_steps"], meta["sampler"]) == (4, "ddim")


def test_sampler_choices_are_the_models(tiny_models, tmp_path, capsys):
    from typing import get_args

    from lightning_pdiff.cli.options import SAMPLERS
    from lightning_pdiff.models.ldm import SamplerKind

    assert set(SAMPLERS) == set(get_args(SamplerKind))
    assert sample(tiny_models, tmp_path / "p.safetensors", "--measures", *MEASURES, "--sampler", "euler") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--sampler: invalid choice: 'euler'" in err
