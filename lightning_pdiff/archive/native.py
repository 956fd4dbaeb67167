"""The native archive file: a standard safetensors file, memory-mapped on load.

Why safetensors: it holds only arrays and a JSON header, so opening a file from anyone runs no code (unlike
pickle), any safetensors reader can inspect it, and each array sits at a known offset so it can be memory-mapped
instead of read. A 10,000-policy humanoid archive (about 2 GB of float32 parameters) is therefore never copied
into RAM by loading; rows are read when a data loader asks for them.

Layout (format version 1, and 2 for a compressed file):

- tensors ``params`` (N, P) float32 or float16, ``measures`` (N, k), ``objectives`` (N,), ``obs_mean`` and
  ``obs_var`` (N, obs), optionally ``traj_lengths`` (N,) and ``extra.<name>`` (N, ...) per-elite fields;
- ``__metadata__``: ``{"format": "lightning_pdiff.archive", "format_version": "1", "archive": <JSON>}`` where the
  JSON holds the policy spec, grid, env, labels and free-form metadata.

Per-elite facts beyond the arrays above are ``extra.<name>`` arrays of numbers. One has a fixed meaning: the
origin of each elite, ``extra.origin`` (uint8), an index into :data:`ORIGINS` (``archive``: an elite of the archive a
run started from, ``model``: a policy the generative model made, ``emitter``: a QD emitter's), which the file also
lists as ``metadata["origins"]``. It is optional, and older files do not have it: :func:`elite_origins` reads their
elites as ``archive``. Readers that do not know it see one more extra array.

Compressed files (``compress=True``, format version 2) store ``params`` as one ``params.lzma`` U8 tensor and its
codec in ``__metadata__["params_codec"]``. The codec is lossless and is chosen for policy parameters:

- the (N, P) matrix is stored parameter-major (each parameter's N values side by side, and elites of one archive
  mostly share a parameter's scale);
- its bytes are split into planes, so every high byte (sign, exponent) is next to other high bytes;
- then LZMA (preset 6) compresses the planes.

For the shipped float16 archives this takes the files to 75% (the 1000-step one, 48.4 -> 36.6 MB) and 69% of their
size. Decoding costs about 2 s per 50 MB. The low mantissa bytes are close to random, so no lossless coder gets far
below this. A compressed file is still standard safetensors: any reader sees the U8 blob and the metadata.

The file is written by hand (header then one array at a time) so saving a memory-mapped archive does not
materialise it either; :func:`save_archive` writes to a temporary file and renames it, so a crash never leaves a
half-written archive in place of a good one.
"""

from __future__ import annotations

import errno
import json
import lzma
import os
import struct
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lightning_pdiff.archive.archive import Archive, ArchiveError, EnvInfo, GridSpec
from lightning_pdiff.archive.files import WriteError, atomic_writer
from lightning_pdiff.archive.spec import PolicySpec

FORMAT_NAME = "lightning_pdiff.archive"
FORMAT_VERSION = 2
#: The params codec of a compressed (version 2) file.
CODEC_NAME = "planes-lzma"
_LZMA_PRESET = 6
SUFFIX = ".safetensors"

_DTYPES = {
    np.dtype("float64"): "F64",
    np.dtype("float32"): "F32",
    np.dtype("float16"): "F16",
    np.dtype("int64"): "I64",
    np.dtype("int32"): "I32",
    np.dtype("uint8"): "U8",
    np.dtype("bool"): "BOOL",
}
_NP_DTYPES = {v: k for k, v in _DTYPES.items()}
_FLOAT_ARRAYS = ("params", "measures", "objectives", "obs_mean", "obs_var")
_CHUNK_ROWS = 4096
_MAX_HEADER = 100 * 1024 * 1024


#: Where an elite came from, by its code in ``extra.origin`` (module docstring).
ORIGINS = ("archive", "model", "emitter")


def elite_origins(archive: Archive) -> list[str]:
    """Each elite's origin (:data:`ORIGINS`): ``extras["origin"]`` named, or ``archive`` for every elite of an archive
    that does not record it.

    Raises:
        ArchiveError: codes outside :data:`ORIGINS`.
    """
    codes = archive.extras.get("origin")
    if codes is None:
        return ["archive"] * len(archive)
    codes = np.asarray(codes, np.int64)
    if len(codes) and (codes.min() < 0 or codes.max() >= len(ORIGINS)):
        raise ArchiveError(f"{archive.source or 'archive'}: extra.origin holds codes outside 0..{len(ORIGINS) - 1} "
                           f"({', '.join(ORIGINS)})")
    return [ORIGINS[c] for c in codes]


def is_native(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a safetensors file written by this project (checks the header only)."""
    try:
        header = _read_header(Path(path))
    except (ArchiveError, OSError):
        return False
    return header.get("__metadata__", {}).get("format") == FORMAT_NAME


def save_archive(
    archive: Archive,
    path: str | os.PathLike,
    overwrite: bool = False,
    param_dtype: Literal["float32", "float16"] = "float32",
    compress: bool = False,
) -> Path:
    """Write ``archive`` to ``path`` in the native format.

    Args:
        archive: The archive to write.
        path: Destination file (conventionally ``*.safetensors``).
        overwrite: Replace an existing file. Without it an existing file is never touched.
        param_dtype: Storage dtype of ``params``; ``float16`` halves the file, loading restores float32.
        compress: Store ``params`` losslessly compressed (format version 2, see the module docstring). The file
            shrinks by a quarter to a third; loading then decodes the parameters into memory instead of mapping
            them, and compressing takes about 80 s per 50 MB.

    Returns:
        The path written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        WriteError: the file cannot be written (full disk, read-only folder, ...); ``path`` is left as it was.
    """
    path = Path(path)
    if path.is_dir():
        raise WriteError(path, OSError(errno.EISDIR, "it is a directory"))
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True / --overwrite to replace it)")
    codec: dict[str, Any] | None = None
    params_entry: tuple[str, tuple[np.ndarray, np.dtype]]
    if compress:
        blob, codec = encode_params(archive.params, np.dtype(param_dtype))
        params_entry = ("params.lzma", (blob, np.dtype("uint8")))
    else:
        params_entry = ("params", (archive.params, np.dtype(param_dtype)))
    arrays: dict[str, tuple[np.ndarray, np.dtype]] = {
        params_entry[0]: params_entry[1],
        "measures": (archive.measures, np.dtype("float32")),
        "objectives": (archive.objectives, np.dtype("float32")),
        "obs_mean": (archive.obs_mean, np.dtype("float32")),
        "obs_var": (archive.obs_var, np.dtype("float32")),
    }
    if archive.traj_lengths is not None:
        arrays["traj_lengths"] = (archive.traj_lengths, np.dtype("int32"))
    for name, value in archive.extras.items():
        value = np.asarray(value)
        if value.dtype not in _DTYPES:
            raise TypeError(f"extra field {name!r} has unsupported dtype {value.dtype}")
        arrays[f"extra.{name}"] = (value, value.dtype)

    doc = {
        "spec": archive.spec.to_dict(),
        "grid": archive.grid.to_dict(),
        "env": archive.env.to_dict() if archive.env else None,
        "labels": archive.labels,
        "metadata": archive.metadata,
    }
    header: dict[str, Any] = {
        "__metadata__": {
            "format": FORMAT_NAME,
            # Uncompressed files stay version 1, so that older releases still read them.
            "format_version": "2" if compress else "1",
            "archive": json.dumps(doc),
        }
    }
    if codec is not None:
        header["__metadata__"]["params_codec"] = json.dumps(codec)
    offset = 0
    for name, (value, dtype) in arrays.items():
        nbytes = int(np.prod(value.shape)) * dtype.itemsize
        header[name] = {"dtype": _DTYPES[dtype], "shape": list(value.shape), "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # safetensors pads the header to 8 bytes so arrays stay aligned

    with atomic_writer(path) as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for value, dtype in arrays.values():
            for s in range(0, max(len(value), 1), _CHUNK_ROWS):
                block = np.ascontiguousarray(np.asarray(value[s : s + _CHUNK_ROWS]), dtype=dtype)
                f.write(block.astype(dtype.newbyteorder("<"), copy=False).tobytes())
    return path


def recorded_env(path: str | os.PathLike) -> EnvInfo | None:
    """The env a native archive records (``None``: none), read from its header alone.

    Raises:
        ArchiveError: not a native archive, or a corrupt header.
    """
    path = Path(path)
    meta = _read_header(path).get("__metadata__", {})
    if meta.get("format") != FORMAT_NAME:
        raise ArchiveError(f"{path}: a safetensors file, but not a lightning_pdiff archive (no format tag)")
    try:
        doc = json.loads(meta["archive"])
        return EnvInfo.from_dict(doc["env"]) if doc.get("env") else None
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ArchiveError(f"{path}: corrupt archive header ({e})") from None


def load_archive_native(path: str | os.PathLike, mmap: bool = True) -> Archive:
    """Read a native archive.

    Args:
        path: A file written by :func:`save_archive`.
        mmap: Memory-map float32 ``params`` (read lazily, never copied). float16 storage is converted to float32
            in memory.

    Raises:
        ArchiveError: not a native archive, an unknown version, a truncated file or an inconsistent header.
    """
    path = Path(path)
    header = _read_header(path)
    meta = header.pop("__metadata__", {})
    if meta.get("format") != FORMAT_NAME:
        raise ArchiveError(f"{path}: a safetensors file, but not a lightning_pdiff archive (no format tag)")
    raw_version = meta.get("format_version", "-1")
    try:
        version = int(raw_version)
    except (TypeError, ValueError):
        raise ArchiveError(
            f"{path}: format_version {raw_version!r} in the header is not a number (the file is damaged or was "
            "not written by lightning_pdiff; re-export it with `pdiff archive convert`)"
        ) from None
    if version > FORMAT_VERSION or version < 1:
        raise ArchiveError(
            f"{path}: archive format version {version} is not supported (this release reads 1..{FORMAT_VERSION})"
        )
    try:
        doc = json.loads(meta["archive"])
        spec = PolicySpec.from_dict(doc["spec"])
        grid = GridSpec.from_dict(doc["grid"])
        env = EnvInfo.from_dict(doc["env"]) if doc.get("env") else None
    except (KeyError, TypeError, ValueError) as e:
        raise ArchiveError(f"{path}: corrupt archive header ({e})") from None

    data_start = 8 + int(header.pop("__header_len__"))
    file_size = path.stat().st_size
    arrays: dict[str, np.ndarray] = {}
    for name, info in header.items():
        try:
            dtype = _NP_DTYPES[info["dtype"]]
            shape = tuple(int(s) for s in info["shape"])
            begin, end = (int(x) for x in info["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise ArchiveError(f"{path}: corrupt entry {name!r} in the header") from None
        if end - begin != int(np.prod(shape)) * dtype.itemsize:
            raise ArchiveError(f"{path}: entry {name!r} has {end - begin} bytes for shape {shape}")
        if data_start + end > file_size:
            raise ArchiveError(
                f"{path}: file is truncated ({file_size} bytes, {name!r} needs {data_start + end})"
            )
        if int(np.prod(shape)) == 0:
            arrays[name] = np.zeros(shape, dtype=dtype)
        elif mmap and name == "params" and dtype == np.float32:
            arrays[name] = np.memmap(path, dtype="<f4", mode="r", offset=data_start + begin, shape=shape)
        else:
            with open(path, "rb") as f:
                f.seek(data_start + begin)
                arrays[name] = np.frombuffer(f.read(end - begin), dtype=dtype.newbyteorder("<")).reshape(shape)
    if "params.lzma" in arrays:
        arrays["params"] = decode_params(path, arrays.pop("params.lzma"), meta.get("params_codec"))
    missing = {"params", "measures", "objectives", "obs_mean", "obs_var"} - arrays.keys()
    if missing:
        raise ArchiveError(f"{path}: missing arrays {sorted(missing)}")
    for name in _FLOAT_ARRAYS:
        # Casting would hide a damaged or foreign file: integer "parameters" are not a policy.
        if arrays[name].dtype.kind != "f":
            raise ArchiveError(
                f"{path}: {name} has dtype {arrays[name].dtype}, expected floating point (float32 or float16 "
                "parameters; the file is damaged or was not written by lightning_pdiff)"
            )

    params = arrays["params"]
    if params.dtype != np.float32:
        params = params.astype(np.float32)
    return Archive(
        params=params,
        measures=arrays["measures"].astype(np.float32, copy=False),
        objectives=arrays["objectives"].astype(np.float32, copy=False),
        obs_mean=arrays["obs_mean"].astype(np.float32, copy=False),
        obs_var=arrays["obs_var"].astype(np.float32, copy=False),
        spec=spec,
        grid=grid,
        env=env,
        traj_lengths=arrays.get("traj_lengths"),
        labels=doc.get("labels"),
        extras={k[len("extra.") :]: v for k, v in arrays.items() if k.startswith("extra.")},
        metadata=doc.get("metadata") or {},
        source=str(path),
    )


def encode_params(params: np.ndarray, dtype: np.dtype) -> tuple[np.ndarray, dict[str, Any]]:
    """Compress an (N, P) parameter matrix losslessly at storage ``dtype``: parameter-major byte planes, LZMA.

    Returns:
        The compressed bytes as a uint8 array, and the codec record that :func:`decode_params` needs.
    """
    n, p = params.shape
    stored = np.asarray(params).astype(dtype.newbyteorder("<"))
    # (N, P) -> (P, N) -> bytes per value -> (itemsize, P * N): byte plane k holds byte k of every value.
    planes = np.ascontiguousarray(stored.T).view(np.uint8).reshape(p * n, dtype.itemsize).T
    blob = lzma.compress(np.ascontiguousarray(planes).tobytes(), format=lzma.FORMAT_XZ, preset=_LZMA_PRESET)
    codec = {"codec": CODEC_NAME, "dtype": _DTYPES[dtype], "shape": [int(n), int(p)]}
    return np.frombuffer(blob, dtype=np.uint8), codec


def decode_params(path: Path, blob: np.ndarray, raw_codec: Any) -> np.ndarray:
    """The (N, P) parameters of a compressed file, at their storage dtype (the inverse of :func:`encode_params`).

    Raises:
        ArchiveError: an unknown or missing codec, or bytes that do not decode to the recorded shape.
    """
    try:
        codec = json.loads(raw_codec)
        name = codec["codec"]
        dtype = _NP_DTYPES[codec["dtype"]]
        n, p = (int(x) for x in codec["shape"])
    except (TypeError, ValueError, KeyError):
        raise ArchiveError(f"{path}: compressed parameters without a valid params_codec in the header") from None
    if name != CODEC_NAME:
        raise ArchiveError(f"{path}: parameters compressed with {name!r}, which this release cannot read")
    if n < 0 or p < 0:
        raise ArchiveError(f"{path}: params_codec has a negative shape {[n, p]}")
    expected = n * p * dtype.itemsize
    decoder = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    try:
        # max_length bounds the output: a damaged or hostile file cannot make the decoder fill the memory.
        raw = decoder.decompress(blob.tobytes(), max_length=expected + 1)
    except lzma.LZMAError as e:
        raise ArchiveError(f"{path}: compressed parameters are corrupt ({e})") from None
    if len(raw) != expected or not decoder.eof:
        raise ArchiveError(
            f"{path}: compressed parameters decode to {len(raw)} bytes{'' if decoder.eof else ' or more'}, "
            f"expected {expected} for shape {[n, p]}"
        )
    planes = np.frombuffer(raw, dtype=np.uint8).reshape(dtype.itemsize, p * n)
    values = np.ascontiguousarray(planes.T).view(dtype.newbyteorder("<")).reshape(p, n)
    return np.ascontiguousarray(values.T)


def _read_header(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                raise ArchiveError(f"{path}: file is truncated or empty ({len(head)} bytes)")
            (n,) = struct.unpack("<Q", head)
            if n <= 0 or n > _MAX_HEADER:
                raise ArchiveError(f"{path}: not a safetensors archive (header length {n})")
            raw = f.read(n)
    except FileNotFoundError:
        raise ArchiveError(f"{path}: no such file") from None
    if len(raw) < n:
        raise ArchiveError(f"{path}: file is truncated inside its header")
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ArchiveError(f"{path}: corrupt header (not valid JSON)") from None
    if not isinstance(header, dict):
        raise ArchiveError(f"{path}: corrupt header")
    header["__header_len__"] = n
    return header
