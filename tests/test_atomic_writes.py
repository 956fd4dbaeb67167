"""Every file the project writes goes through lightning_pdiff/archive/files.py, so that a write that fails midway
(a full disk) leaves the earlier file byte for byte and no temporary file behind.

A static check walks the source tree for any other write; the behaviour tests fill the "disk" after a few bytes
while a figure, a report and a checkpoint are written over earlier ones.
"""

from __future__ import annotations

import ast
import errno
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from lightning_pdiff.archive.files import WriteError, write_atomic

REPO = Path(__file__).resolve().parents[1]
#: The folders whose Python files write what the project produces.
SOURCE_FOLDERS = ("lightning_pdiff", "callbacks", "benchmarks", "scripts")

# ------------------------------------------------------------------------------------------- static check
#: ``obj.<method>(target, ...)``: the argument index of the destination (``None``: the receiver is the destination).
WRITE_METHODS = {"savefig": 0, "to_csv": 0, "to_pickle": 0, "to_json": 0, "to_parquet": 0, "to_feather": 0,
                 "to_html": 0, "savez": 0, "savez_compressed": 0, "savetxt": 0, "save_pretrained": 0,
                 "write_text": None, "write_bytes": None}
#: ``module.function(..., target)``: the argument index of the destination.
WRITE_FUNCTIONS = {("np", "save"): 0, ("numpy", "save"): 0, ("torch", "save"): 1, ("json", "dump"): 1,
                   ("pickle", "dump"): 1, ("yaml", "dump"): 1, ("yaml", "safe_dump"): 1}
#: Bare-name calls: the argument index of the destination.
WRITE_NAMES = {"save_file": 1, "SummaryWriter": 0}
#: Writes that stay, each with why: ``(file, call) -> reason``. Every entry must still match a call.
ALLOWED = {
    ("lightning_pdiff/archive/files.py", "os.fdopen"): "the atomic writer itself",
    ("lightning_pdiff/cli/reconstruct.py", "SummaryWriter"):
        "TensorBoard event files are append-only streams (exempt, files.py says so)",
    ("lightning_pdiff/models/ldm/conditioners.py", "save_pretrained"):
        "transformers writes its config and tokenizer into a private temporary folder, read back at once",
    ("benchmarks/_gpu_probe.py", "open"): "a JSON-lines probe log, appended to while the fit runs (a stream)",
    ("benchmarks/gpu_check.py", "open"): "a part's subprocess output, streamed into its log while it runs",
}


def _mode_writes(call: ast.Call, index: int) -> bool:
    mode = call.args[index] if len(call.args) > index else next(
        (k.value for k in call.keywords if k.arg == "mode"), None)
    return isinstance(mode, ast.Constant) and isinstance(mode.value, str) and any(c in mode.value for c in "wax+")


def _write_kind(call: ast.Call) -> tuple[str, ast.expr | None] | None:
    """``(call name, destination expression)`` of a call that writes a file, else ``None``."""
    f = call.func
    arg = lambda i: call.args[i] if len(call.args) > i else None  # noqa: E731
    if isinstance(f, ast.Name):
        if f.id == "open" and _mode_writes(call, 1):
            return "open", arg(0)
        if f.id in WRITE_NAMES:
            return f.id, arg(WRITE_NAMES[f.id])
        return None
    if not isinstance(f, ast.Attribute):
        return None
    owner = f.value.id if isinstance(f.value, ast.Name) else None
    if (owner, f.attr) in WRITE_FUNCTIONS:
        if owner == "yaml" and arg(1) is None and not any(k.arg == "stream" for k in call.keywords):
            return None  # no stream: it returns the text
        return f"{owner}.{f.attr}", arg(WRITE_FUNCTIONS[owner, f.attr])
    if owner == "os" and f.attr in ("open", "fdopen"):
        flags = ast.dump(call)
        if f.attr == "fdopen" or any(flag in flags for flag in ("O_WRONLY", "O_RDWR", "O_CREAT", "O_APPEND")):
            return f"os.{f.attr}", arg(0)
        return None
    if f.attr == "open" and owner != "os" and _mode_writes(call, 0):  # Path(...).open("w")
        return "open", None
    if f.attr in WRITE_METHODS:
        index = WRITE_METHODS[f.attr]
        return f.attr, None if index is None else arg(index)
    return None


def _own_nodes(scope: ast.AST):
    """The nodes of ``scope`` outside the functions defined in it."""
    for child in ast.iter_child_nodes(scope):
        yield child
        if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            yield from _own_nodes(child)


def _safe_names(scope: ast.AST) -> set[str]:
    """Names bound in ``scope`` (not in its inner functions) to an in-memory buffer or an atomic_writer handle."""
    names = set()
    for node in _own_nodes(scope):
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Call):
            if ast.unparse(node.value.func) in ("io.BytesIO", "BytesIO", "io.StringIO", "StringIO"):
                names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        if isinstance(node, (ast.With, ast.AsyncWith)):
            for item in node.items:
                call = item.context_expr
                if (isinstance(call, ast.Call) and ast.unparse(call.func).endswith("atomic_writer")
                        and isinstance(item.optional_vars, ast.Name)):
                    names.add(item.optional_vars.id)
    return names


def raw_writes(path: Path) -> list[tuple[str, int, str]]:
    """``(call, line, source)`` of each write in ``path`` that does not go to a buffer or an atomic writer (a
    function sees the buffers and handles of the functions around it)."""
    found = []

    def visit(scope: ast.AST, outer: frozenset[str]) -> None:
        safe = outer | _safe_names(scope)
        for node in _own_nodes(scope):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(node, safe)
            elif isinstance(node, ast.Call) and (kind := _write_kind(node)) is not None:
                name, target = kind
                if not (isinstance(target, ast.Name) and target.id in safe):
                    found.append((name, node.lineno, ast.unparse(node)[:100]))

    visit(ast.parse(path.read_text(), filename=str(path)), frozenset())
    return sorted(found, key=lambda v: v[1])


def _source_files() -> list[Path]:
    return sorted(p for folder in SOURCE_FOLDERS for p in (REPO / folder).rglob("*.py"))


def test_the_static_check_sees_each_kind_of_raw_write(tmp_path):
    """The check itself: each way of writing a file in place is reported, the atomic ways are not."""
    src = tmp_path / "w.py"
    src.write_text(
        "import io, json, pickle, numpy as np, torch\n"
        "from lightning_pdiff.archive.files import atomic_writer, write_atomic\n"
        "def bad(fig, p, df, obj):\n"
        "    fig.savefig(p)\n"
        "    p.write_text('x')\n"
        "    p.write_bytes(b'x')\n"
        "    np.save(p, obj)\n"
        "    torch.save(obj, p)\n"
        "    df.to_csv(p)\n"
        "    with open(p, 'w') as f:\n"
        "        json.dump(obj, f)\n"
        "    with p.open('ab') as f:\n"
        "        pickle.dump(obj, f)\n"
        "def good(fig, p, obj):\n"
        "    buf = io.BytesIO()\n"
        "    fig.savefig(buf)\n"
        "    np.savez(buf, a=obj)\n"
        "    write_atomic(p, buf.getvalue())\n"
        "    with atomic_writer(p) as f:\n"
        "        torch.save(obj, f)\n"
        "    with open(p) as f:\n"
        "        f.read()\n"
    )
    calls = [c for c, _, _ in raw_writes(src)]
    assert calls == ["savefig", "write_text", "write_bytes", "np.save", "torch.save", "to_csv", "open",
                     "json.dump", "open", "pickle.dump"]


def test_no_file_is_written_outside_the_atomic_writer():
    """Every write in lightning_pdiff/, callbacks/, benchmarks/ and scripts/ goes to a buffer or an atomic_writer
    handle, or is one of the justified streams in ALLOWED (and each of those still exists)."""
    offenders, used = [], set()
    for path in _source_files():
        rel = path.relative_to(REPO).as_posix()
        for call, line, text in raw_writes(path):
            if (rel, call) in ALLOWED:
                used.add((rel, call))
            else:
                offenders.append(f"{rel}:{line}: {text}")
    assert offenders == [], "write these through lightning_pdiff/archive/files.py:\n" + "\n".join(offenders)
    assert used == set(ALLOWED), f"stale allow-list entries: {set(ALLOWED) - used}"


def test_scripts_replace_the_lock_by_a_rename():
    """scripts/lock.sh copies the tested lock next to requirements.lock and renames it over it (no in-place cp)."""
    text = (REPO / "scripts" / "lock.sh").read_text()
    assert 'cp "$lock" requirements.lock\n' not in text
    assert "mv -f requirements.lock.new requirements.lock" in text


# ------------------------------------------------------------------------------------------- a full disk
class _FullDiskFile:
    """A file object that takes ``budget`` more bytes (shared by all files opened under one fault), then fails
    with ENOSPC, as a full disk does. No ``fileno``: writers that would bypass ``write`` (PIL) use it instead."""

    def __init__(self, f, budget: list[int]) -> None:
        self._f, self._budget = f, budget

    def write(self, data) -> int:
        room = self._budget[0]
        if not isinstance(data, str):
            data = memoryview(data).cast("B")  # pickle hands over PickleBuffers
        if len(data) > room:
            self._f.write(data[:room])
            self._f.flush()
            self._budget[0] = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._budget[0] -= len(data)
        return self._f.write(data)

    def fileno(self) -> int:
        raise io.UnsupportedOperation("fileno")

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


@pytest.fixture
def full_disk(monkeypatch):
    """``full_disk(n)``: from now on, files opened for writing by files.py take ``n`` bytes and then fail;
    ``full_disk(None)``: the disk has room again."""
    real = os.fdopen

    def arm(budget: int | None) -> None:
        if budget is None:
            monkeypatch.setattr(os, "fdopen", real)
            return
        left = [budget]

        def fdopen(fd, mode="r", *args, **kwargs):
            f = real(fd, mode, *args, **kwargs)
            return _FullDiskFile(f, left) if any(c in mode for c in "wa") else f

        monkeypatch.setattr(os, "fdopen", fdopen)

    return arm


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones, i.e. temporaries, included) with its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_fault_really_truncates_an_in_place_write(tmp_path, full_disk):
    """The simulated full disk does what the real one did to cdf.png: an in-place write keeps a stub."""
    target = tmp_path / "cdf.png"
    target.write_bytes(b"x" * 10000)
    full_disk(4096)
    fd = os.open(target, os.O_WRONLY | os.O_TRUNC)
    with pytest.raises(OSError), os.fdopen(fd, "wb") as f:
        f.write(b"y" * 10000)
    assert target.read_bytes() == b"y" * 4096


@pytest.mark.parametrize("budget", [0, 100, 4096])
def test_a_failed_write_atomic_keeps_the_earlier_file(tmp_path, full_disk, budget):
    target = tmp_path / "report.json"
    write_atomic(target, json.dumps({"coverage_ratio": 0.9}))
    before = _snapshot(tmp_path)
    full_disk(budget)
    with pytest.raises(WriteError) as info:
        write_atomic(target, json.dumps({"coverage_ratio": 0.1, "pad": "z" * 20000}))
    assert _snapshot(tmp_path) == before  # the old report, and no temporary file
    assert str(target) in str(info.value) and "free some space" in str(info.value)


def test_save_figure_on_a_full_disk_keeps_the_earlier_png(tmp_path, full_disk):
    from lightning_pdiff.evaluation.metrics import objective_cdf
    from lightning_pdiff.evaluation.plots import cdf_figure, save_figure

    rng = np.random.default_rng(0)
    path = save_figure(cdf_figure({"a": objective_cdf(rng.normal(size=50), 100)}), tmp_path / "out" / "cdf.png")
    before = _snapshot(tmp_path)
    assert before["out/cdf.png"].startswith(b"\x89PNG")
    full_disk(4096)
    with pytest.raises(WriteError):
        save_figure(cdf_figure({"b": objective_cdf(rng.normal(size=80), 100)}), path)
    assert _snapshot(tmp_path) == before


def _seed_result(seed: int):
    from lightning_pdiff.archive.archive import GridSpec
    from lightning_pdiff.evaluation.fidelity import SeedResult
    from lightning_pdiff.evaluation.reconstruction import reconstruct_archive

    grid = GridSpec((10, 10), (0.0, 0.0), (1.0, 1.0))
    rng = np.random.default_rng(seed)
    m = rng.uniform(size=(200, 2))
    obj = 100 * m.sum(1) + rng.normal(0, 5, 200)
    return SeedResult(0, reconstruct_archive(obj, m, grid), reconstruct_archive(0.8 * obj[:120], m[:120], grid),
                      reconstruct_archive(obj[:180], m[:180], grid), {"coverage_ratio": 0.6})


#: The report's files in the order the writer writes them.
REPORT_FILES = ("cdf.png", "heatmaps.png", "report.json")


@pytest.mark.parametrize("failing", REPORT_FILES)
def test_a_failing_overwrite_of_a_report_keeps_the_earlier_report(tmp_path, full_disk, failing):
    """The reported case: ``pdiff evaluate baseline --overwrite`` onto an earlier report with the disk full.
    The report writer fails in ``failing``; that file and every later one are left as they were, byte for byte
    (cdf.png included), the ones before it are the new ones, whole, and nothing half-written lies beside them."""
    from lightning_pdiff.cli.reconstruct import write_outputs

    def write(folder: Path, seed: int) -> None:
        write_outputs(folder, {"coverage_ratio": seed / 10, "seeds": [0]}, [_seed_result(seed)], "PCA-64",
                      tensorboard=False)

    out = tmp_path / "reports" / "pca64"
    write(out, 1)
    old = _snapshot(out)
    write(tmp_path / "dry", 2)
    new = _snapshot(tmp_path / "dry")
    assert set(old) == set(new) == set(REPORT_FILES) and all(old[k] != new[k] for k in old)
    index = REPORT_FILES.index(failing)
    full_disk(sum(len(new[name]) for name in REPORT_FILES[:index]) + min(4096, len(new[failing]) // 2))
    with pytest.raises(WriteError) as info:
        write(out, 2)
    assert _snapshot(out) == {name: (new if i < index else old)[name] for i, name in enumerate(REPORT_FILES)}
    assert str(out / failing) in str(info.value)
    assert "nothing was replaced" in str(info.value) and "No space left" in str(info.value)


# ------------------------------------------------------------------------------------------- checkpoints
def test_a_checkpoint_save_on_a_full_disk_keeps_the_earlier_checkpoint(tmp_path, full_disk):
    from lightning_pdiff.cli.lightning import AtomicCheckpointIO

    io_ = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io_.save_checkpoint({"epoch": 1, "state_dict": {"w": torch.arange(10.0)}}, path)
    before = _snapshot(tmp_path)
    assert io_.load_checkpoint(path, weights_only=True)["epoch"] == 1
    full_disk(4096)
    with pytest.raises(WriteError):
        io_.save_checkpoint({"epoch": 2, "state_dict": {"w": torch.randn(100_000)}}, path)
    assert _snapshot(tmp_path) == before
    assert io_.load_checkpoint(path, weights_only=True)["epoch"] == 1


@pytest.fixture(scope="module")
def tiny_archive(tmp_path_factory) -> Path:
    from lightning_pdiff.archive import PolicySpec, save_archive
    from lightning_pdiff.testing.fixtures import make_archive

    archive = make_archive(30, PolicySpec(17, 6, (16, 16)), grid_dims=(10, 10), seed=0, episode_length=50)
    return save_archive(archive, tmp_path_factory.mktemp("archive") / "walker2d_tiny.safetensors")


@pytest.mark.parametrize("own", [False, True])
def test_pdiff_fit_saves_checkpoints_atomically_unless_told_otherwise(tiny_archive, tmp_path, monkeypatch, own):
    """``pdiff fit``'s trainer saves through AtomicCheckpointIO; a CheckpointIO named in ``trainer.plugins`` wins."""
    from lightning.fabric.plugins import TorchCheckpointIO

    from lightning_pdiff.cli.lightning import AtomicCheckpointIO, build_cli

    monkeypatch.chdir(tmp_path)
    config = REPO / "tests" / "conf" / "vae_tiny.yaml"
    extra = ['--trainer.plugins=[{"class_path": "lightning.fabric.plugins.TorchCheckpointIO"}]'] if own else []
    cli = build_cli(["--config", str(config), f"--data.init_args.archive_path={tiny_archive}", *extra], run=False)
    checkpoint_io = cli.trainer.strategy.checkpoint_io
    if own:
        assert type(checkpoint_io) is TorchCheckpointIO
    else:
        assert isinstance(checkpoint_io, AtomicCheckpointIO)


# ------------------------------------------------------------------------------------------- other writers
def test_the_fixture_files_are_written_whole(tmp_path, full_disk):
    """``python -m lightning_pdiff.testing.fixtures``: a failure leaves no half file; a rerun writes them all."""
    from lightning_pdiff.testing.fixtures import main

    full_disk(10000)
    with pytest.raises(WriteError):
        main(["--out", str(tmp_path), "--num-elites", "4"])
    assert _snapshot(tmp_path) == {}
    full_disk(None)
    main(["--out", str(tmp_path), "--num-elites", "4"])
    files = _snapshot(tmp_path)
    assert set(files) == {"ppga_walker2d.pkl", "pyribs_walker2d.pkl", "pyribs_walker2d.csv"}
    assert files["pyribs_walker2d.csv"].startswith(b"solution_0,")
