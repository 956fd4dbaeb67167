"""Install checks: the platform record, a broken Brax install reported in one line, `pdiff doctor`."""

from __future__ import annotations

import json

import pytest

from lightning_pdiff.cli.main import main
from lightning_pdiff.platform import EnvBuildError, package_versions, platform_info, same_platform


def test_platform_record_names_versions_and_cpu():
    info = platform_info()
    assert info["packages"]["jax"] == package_versions(("jax",))["jax"]
    assert set(info["packages"]) >= {"torch", "lightning", "jax", "brax", "mujoco", "ribs", "transformers"}
    assert info["cpu"]["model"] and isinstance(info["cpu"]["vector_flags"], list)
    assert same_platform(info)
    other_cpu = {**info, "cpu": {**info["cpu"], "vector_flags": ["sse4_2"]}}
    other_mujoco = {**info, "packages": {**info["packages"], "mujoco": "0.0"}}
    assert not same_platform(other_cpu) and not same_platform(other_mujoco) and not same_platform(None)


def test_an_xla_isa_cap_is_another_platform(monkeypatch):
    """`XLA_FLAGS=--xla_cpu_max_isa=AVX2` compiles as for an older CPU: replays under it expect the tolerance."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    native = platform_info()
    assert "xla_cpu_max_isa" not in native["cpu"]
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1 --xla_cpu_max_isa=avx2")
    capped = platform_info()
    assert capped["cpu"]["xla_cpu_max_isa"] == "AVX2"
    assert not same_platform(native) and same_platform(capped)


@pytest.fixture
def broken_brax(monkeypatch):
    """brax.envs.get_environment failing as it does under mujoco 4.1 (MjModel lost geom_solmix)."""
    from brax import envs

    def fail(*args, **kwargs):
        raise AttributeError("'mujoco._structs.MjModel' object has no attribute 'geom_solmix'")

    monkeypatch.setattr(envs, "get_environment", fail)


def test_an_env_that_cannot_be_built_names_the_versions_and_the_fix(broken_brax):
    from lightning_pdiff.envs import make_env

    with pytest.raises(EnvBuildError) as info:
        make_env("walker2d")
    msg = str(info.value)
    assert "\n" not in msg and "geom_solmix" in msg and "scripts/setup.sh" in msg
    assert f"mujoco {package_versions(('mujoco',))['mujoco']}" in msg


def test_doctor_reports_a_broken_install_in_one_line_with_exit_2(broken_brax, capsys):
    assert main(["doctor"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pdiff: error: brax could not build walker2d")


def test_doctor_json_on_a_working_install(capsys):
    assert main(["doctor", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["brax_env_builds"] is True and out["brax_problem"] is None
    assert out["packages"]["brax"] and out["cpu"]["model"]
    # The venv the suite runs in is the locked set (setup.sh), so nothing that matters differs from the lock.
    assert out["differs_from_lock"] == {}


def test_importing_brax_prints_nothing():
    import subprocess
    import sys

    code = "from lightning_pdiff.envs import make_env; make_env('walker2d')"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "Failed to import warp" not in res.stdout + res.stderr
