"""What the commands compute lives in the library, callable without a command line: which archive and env a
checkpoint runs on, its compression ratio and the checks of a condition. The commands only parse and print, and
share their options through ``lightning_pdiff.cli.options`` instead of importing each other."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from lightning_pdiff.archive import PolicySpec, load_archive, save_archive
from lightning_pdiff.models.compression import count_parameters, model_compression
from lightning_pdiff.models.loading import (
    check_conditions,
    load_model,
    model_archive,
    model_env,
    training_archive_if_readable,
)
from lightning_pdiff.testing.fixtures import make_archive

CLI = Path(__file__).resolve().parents[1] / "lightning_pdiff" / "cli"


def test_the_training_archive_is_found_and_checked_against_the_model(tiny_models, tmp_path):
    loaded = load_model(tiny_models["ldm"])
    path, archive = model_archive(loaded)
    assert Path(path) == tiny_models["archive"] and len(archive) == 30
    other = save_archive(make_archive(8, PolicySpec(17, 6, (8,)), grid_dims=(10, 10), seed=1), tmp_path / "o.safetensors")
    with pytest.raises(ValueError, match="differ from the model's") as e:
        model_archive(loaded, str(other))
    assert str(other) in str(e.value) and str(tiny_models["ldm"]) in str(e.value)
    # Composition draws conditions from any archive of the env: no policy check there.
    assert model_archive(loaded, str(other), check_policies=False)[0] == str(other)


def test_a_model_without_its_archive_says_why_and_needs_the_env(tiny_models, tmp_path):
    loaded = load_model(tiny_models["ldm"])
    loaded.archive_path, loaded.archive_absolute = str(tmp_path / "gone.safetensors"), None
    archive, why = training_archive_if_readable(loaded)
    assert archive is None and "gone.safetensors" in why and "not found" in why
    with pytest.raises(ValueError, match="the env is unknown.*not found.*pass --env"):
        model_env(loaded, archive, why)
    env = model_env(loaded, archive, why, name="walker2d", episode_length=200)
    assert env == {"name": "walker2d", "backend": "spring", "episode_length": 200}
    with pytest.raises(ValueError, match="does not fit hopper"):  # (16, 16) walker2d actors
        model_env(loaded, None, "", name="hopper")


def test_the_recorded_env_is_the_default(tiny_models):
    loaded = load_model(tiny_models["ldm"])
    archive, why = training_archive_if_readable(loaded)
    assert why == "" and model_env(loaded, archive) == {
        "name": archive.env.name, "backend": archive.env.backend, "episode_length": archive.env.episode_length}


def test_conditions_are_checked_against_the_archive(tiny_models):
    text = load_model(tiny_models["ldm_text"])
    archive = load_archive(tiny_models["archive"])
    check_conditions(text, archive, "a.safetensors")  # labelled: fine
    archive.labels = None
    with pytest.raises(ValueError, match="a.safetensors: has no labels for the text model .*pass --labels"):
        check_conditions(text, archive, "a.safetensors")
    check_conditions(load_model(tiny_models["vae"]), archive, "a.safetensors")  # a VAE needs no conditions


def test_compression_counts_the_decoder_and_the_diffusion_network(tiny_models):
    archive = load_archive(tiny_models["archive"])
    vae = load_model(tiny_models["vae"]).model
    decoder = count_parameters(vae.vae.decoder)
    report = model_compression(vae, len(archive), archive.spec)
    assert report == {"compression_ratio": 30 * archive.spec.num_params / decoder, "model_parameters": decoder,
                      "archive_parameters": 30 * archive.spec.num_params}
    ldm = load_model(tiny_models["ldm"]).model
    with_diffusion = model_compression(ldm, len(archive), archive.spec)
    assert with_diffusion["model_parameters"] == count_parameters(ldm.vae.decoder) + count_parameters(ldm.diffusion)
    assert "compression_ratio_without_text_encoder" not in with_diffusion
    text = model_compression(load_model(tiny_models["ldm_text"]).model, len(archive), archive.spec)
    assert text["compression_ratio_without_text_encoder"] > text["compression_ratio"]


def test_command_modules_do_not_import_each_other():
    """Shared options come from cli/options.py, and the helpers every command may use (what Ctrl-C kept, a fit's
    progress lines) from their own modules; only the registries (main, evaluate) name the commands, quickstart
    runs the Lightning CLI, and distill runs it and then ``evaluate reconstruct`` through pdiff's own parser (its
    progress lines in distill_progress)."""
    shared = {f"lightning_pdiff.cli.{name}" for name in ("options", "interrupt", "interrupt_fit", "progress")}
    allowed = {"main.py": None, "evaluate.py": None, "quickstart.py": {"lightning_pdiff.cli.lightning"},
               "distill.py": {f"lightning_pdiff.cli.{name}" for name in ("lightning", "main", "distill_progress")}}
    for path in CLI.glob("*.py"):
        imported = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lightning_pdiff.cli"):
                imported |= {node.module} if node.module != "lightning_pdiff.cli" else {
                    f"lightning_pdiff.cli.{a.name}" for a in node.names}
        imported -= shared
        if path.name in allowed:
            assert allowed[path.name] is None or imported <= allowed[path.name], (path.name, imported)
        else:
            assert not imported, (path.name, imported)
