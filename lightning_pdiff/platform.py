"""What a result depends on besides its inputs: package versions and the host CPU.

Brax rollouts on CPU are bit-exact only on the same CPU and the same versions (XLA compiles for the host's
vector extensions, and the versions decide the physics constants). The archive generator records
:func:`platform_info` in every archive it writes, so a replay can tell "same platform: expect equality" from
"other platform: expect a tolerance". ``pdiff doctor`` prints the same facts.

``XLA_FLAGS=--xla_cpu_max_isa=<ISA>`` caps the instruction set XLA compiles for. XLA ignores a value it does not
know (it logs one line and compiles for the host's own instruction set), so :func:`check_xla_flags` refuses such a
value before Brax or JAX compiles anything: every env build (:func:`lightning_pdiff.envs.make_env`) and every platform
record checks it.
"""

from __future__ import annotations

import os
import platform
import re
from importlib import metadata
from typing import Any

#: The distributions whose versions decide what a run computes (rollouts, training, text encoders).
KEY_PACKAGES: tuple[str, ...] = (
    "torch", "lightning", "jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "ribs", "transformers", "numpy",
)

#: The distributions whose versions decide a Brax rollout's bits.
ROLLOUT_PACKAGES: tuple[str, ...] = ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "numpy")

#: CPU flags that change what XLA emits for the rollouts (vector widths, FMA).
_VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "asimd", "sve")


#: The ``--xla_cpu_max_isa`` values XLA accepts on x86 CPUs, oldest first, in any case (XLA's ``CpuFeatureFromString``
#: upper-cases the value; the flag's help in jaxlib 0.10.2 lists these). ``AMX`` means AMX_BF16 and AMX_INT8.
XLA_MAX_ISA_X86: tuple[str, ...] = ("SSE4_2", "AVX", "AVX2", "AVX512", "AVX512_VNNI", "AVX512_BF16", "AMX", "AMX_FP16")

#: The same on AArch64 CPUs (XLA ignores these on x86, and the x86 ones on AArch64).
XLA_MAX_ISA_AARCH64: tuple[str, ...] = ("NEON", "SVE", "SVE2")


class XlaFlagsError(ValueError):
    """``XLA_FLAGS`` holds a value that XLA would ignore (the message names the flag, the value and the accepted
    ones)."""


class EnvBuildError(RuntimeError):
    """Brax could not build an env: almost always an untested version of brax, mujoco or jax."""


def install_hint(problem: str) -> str:
    """``problem`` with the installed rollout versions and the fix, as one line."""
    v = package_versions(("brax", "mujoco", "mujoco-mjx", "jax", "jaxlib"))
    versions = ", ".join(f"{k} {v[k] or 'missing'}" for k in v)
    return (f"{problem}; installed: {versions}. These are not the tested versions: `bash scripts/setup.sh` "
            "installs the locked set (requirements.lock), and `pdiff doctor` checks an install")


def package_versions(names: tuple[str, ...] = KEY_PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution (``None`` where it is not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_info() -> dict[str, Any]:
    """CPU model and the vector extensions XLA can use (from ``/proc/cpuinfo`` on Linux)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model in ("", platform.machine(), platform.processor()):
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    info: dict[str, Any] = {"machine": platform.machine(), "model": model,
                            "vector_flags": [f for f in _VECTOR_FLAGS if f in flags]}
    if isa := xla_max_isa():
        info["xla_cpu_max_isa"] = isa
    return info


def xla_max_isa() -> str | None:
    """The instruction set XLA is capped at by ``XLA_FLAGS=--xla_cpu_max_isa=...`` (``None``: the host's own).

    Under such a cap XLA compiles as for an older CPU, so its rollouts differ from the host's own: a platform
    record with a cap never matches one without.

    Raises:
        XlaFlagsError: a value XLA would ignore (:func:`check_xla_flags`).
    """
    return check_xla_flags()


def accepted_max_isa(machine: str | None = None) -> tuple[str, ...]:
    """The ``--xla_cpu_max_isa`` values XLA acts on for a CPU architecture (``platform.machine()`` by default)."""
    machine = (machine or platform.machine()).lower()
    if machine in ("x86_64", "amd64", "i386", "i686", "x86"):
        return XLA_MAX_ISA_X86
    if machine in ("aarch64", "arm64"):
        return XLA_MAX_ISA_AARCH64
    return XLA_MAX_ISA_X86 + XLA_MAX_ISA_AARCH64


def check_xla_flags(flags: str | None = None, machine: str | None = None) -> str | None:
    """The cap ``--xla_cpu_max_isa=...`` in ``flags`` (default ``$XLA_FLAGS``) sets, upper-case, ``None`` if none.

    Args:
        flags: The flags (``XLA_FLAGS``'s value).
        machine: The CPU architecture (default: this machine's).

    Raises:
        XlaFlagsError: a value XLA does not act on for this architecture (XLA itself would ignore it with a log
            line and compile for the host's own instruction set), on one line naming ``XLA_FLAGS``, the value and
            the accepted values.
    """
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    found = re.findall(r"--xla_cpu_max_isa=(\S*)", flags)
    machine = machine or platform.machine()
    accepted = accepted_max_isa(machine)
    for value in found:
        if value.upper() not in accepted:
            raise XlaFlagsError(
                f"XLA_FLAGS: --xla_cpu_max_isa={value} is not an instruction set XLA knows on {machine} (XLA "
                f"would ignore it and compile for this CPU's own; give one of {', '.join(accepted)}, in any case, "
                "or leave the flag out)"
            )
    return found[-1].upper() if found else None


def platform_info() -> dict[str, Any]:
    """The facts an archive records about where it was made: key package versions, Python, CPU."""
    return {"packages": package_versions(), "python": platform.python_version(), "cpu": cpu_info()}


def same_platform(recorded: dict[str, Any] | None, current: dict[str, Any] | None = None) -> bool:
    """Whether ``recorded`` (an archive's ``metadata["platform"]``) names this machine's packages and CPU.

    ``False`` when nothing was recorded: an archive without a record cannot promise bit-exact replay.
    """
    if not recorded:
        return False
    current = current or platform_info()
    same_packages = all(
        recorded.get("packages", {}).get(p) == current["packages"].get(p) for p in ROLLOUT_PACKAGES
    )
    rc, cc = recorded.get("cpu", {}), current["cpu"]
    return (same_packages and rc.get("model") == cc["model"] and rc.get("vector_flags") == cc["vector_flags"]
            and rc.get("xla_cpu_max_isa") == cc.get("xla_cpu_max_isa"))
