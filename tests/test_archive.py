"""Archive model, native format and readers: round trips, PPGA and pyribs layouts, every bad input."""

from __future__ import annotations

import json
import pickle
import struct

import numpy as np
import pandas as pd
import pytest

from lightning_pdiff.archive import (
    Archive,
    ArchiveError,
    GridSpec,
    UntrustedPickleError,
    load_archive,
    save_archive,
)
from lightning_pdiff.testing.fixtures import make_archive, ppga_dataframe, pyribs_grid_archive


def assert_same(a: Archive, b: Archive, params_exact: bool = True) -> None:
    if params_exact:
        np.testing.assert_array_equal(np.asarray(a.params), np.asarray(b.params))
    for name in ("measures", "objectives", "obs_mean", "obs_var"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.spec == b.spec


# ------------------------------------------------------------------------------------- the model
def test_qd_score_conventions_and_coverage_by_hand():
    a = make_archive(6, grid_dims=(4, 4), seed=3)
    obj = a.objectives.astype(np.float64)
    assert a.qd_score("pyribs") == pytest.approx(obj.sum())
    assert a.qd_score("pyribs", offset=-100.0) == pytest.approx((obj + 100.0).sum())
    assert a.qd_score("ppga") == pytest.approx((obj + 1.413 * a.traj_lengths).sum())
    assert a.qd_score("ppga", offset=2.0) == pytest.approx((obj + 2.0 * a.traj_lengths).sum())
    assert a.coverage == pytest.approx(6 / 16)


def test_grid_cell_index_matches_pyribs():
    from ribs.archives import GridArchive

    grid = GridSpec((5, 7), (0.0, -1.0), (1.0, 2.0))
    ga = GridArchive(solution_dim=1, dims=grid.dims, ranges=grid.ranges)
    m = np.random.default_rng(0).uniform([-0.1, -1.2], [1.1, 2.2], (500, 2))
    m[:5] = [[0.2, 0.2], [0.4, -1.0], [1.0, 2.0], [0.0, -1.0], [0.6, 0.5]]  # boundaries included
    np.testing.assert_array_equal(grid.cell_index(m), ga.index_of(m))


def test_select_keeps_rows_in_requested_order(small_archive):
    sub = small_archive.select([5, 1, 9])
    np.testing.assert_array_equal(sub.params, np.asarray(small_archive.params)[[5, 1, 9]])
    assert sub.labels == [small_archive.labels[i] for i in (5, 1, 9)]
    assert len(sub) == 3


# ------------------------------------------------------------------------------------- native format
def test_native_round_trip_is_exact_and_memory_mapped(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "a.safetensors")
    back = load_archive(path)
    assert_same(small_archive, back)
    assert isinstance(back.params, np.memmap)  # not read into RAM
    assert back.labels == small_archive.labels
    assert back.grid == small_archive.grid and back.env == small_archive.env
    np.testing.assert_array_equal(back.traj_lengths, small_archive.traj_lengths)
    assert back.metadata == small_archive.metadata


def test_native_file_is_standard_safetensors(tmp_path, small_archive):
    from safetensors import safe_open

    path = save_archive(small_archive, tmp_path / "a.safetensors")
    with safe_open(str(path), framework="np") as f:
        np.testing.assert_array_equal(f.get_tensor("params"), small_archive.params)
        assert f.metadata()["format_version"] == "1"


def test_float16_storage_restores_float32(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "a16.safetensors", param_dtype="float16")
    back = load_archive(path)
    assert back.params.dtype == np.float32
    np.testing.assert_array_equal(back.params, small_archive.params.astype(np.float16).astype(np.float32))
    assert path.stat().st_size < 0.6 * save_archive(small_archive, tmp_path / "a32.safetensors").stat().st_size


def test_save_never_overwrites_unless_asked(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "a.safetensors")
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="already exists"):
        save_archive(small_archive.select([0, 1]), path)
    assert path.read_bytes() == before
    save_archive(small_archive.select([0, 1]), path, overwrite=True)
    assert len(load_archive(path)) == 2


def test_extra_fields_round_trip(tmp_path, small_archive):
    a = small_archive.select(range(len(small_archive)))
    a.extras["eval_seed"] = np.arange(len(a), dtype=np.int64)
    back = load_archive(save_archive(a, tmp_path / "x.safetensors"))
    np.testing.assert_array_equal(back.extras["eval_seed"], a.extras["eval_seed"])


# ------------------------------------------------------------------------------------- readers
@pytest.mark.parametrize("normalizer_as", ["state_dict", "object"])
def test_ppga_dataframe_reader(tmp_path, small_archive, normalizer_as):
    path = tmp_path / "ppga.pkl"
    df = ppga_dataframe(small_archive, normalizer_as=normalizer_as)
    assert list(df.columns[:4]) == ["index", "measure_0", "measure_1", "objective"]
    df.to_pickle(path)
    back = load_archive(path, trust_pickle=True, env="walker2d", grid_dims=(10, 10))
    assert_same(small_archive, back)
    np.testing.assert_array_equal(back.traj_lengths, small_archive.traj_lengths)
    assert back.env.backend == "brax-v1"  # PPGA archives come from Brax v1
    assert back.qd_score("ppga") == pytest.approx(small_archive.qd_score("ppga"), rel=1e-6)


def test_ppga_reader_without_normalizer_uses_env_dims(tmp_path, small_archive):
    df = ppga_dataframe(small_archive).drop(columns=["metadata"])
    df.to_pickle(tmp_path / "p.pkl")
    back = load_archive(tmp_path / "p.pkl", trust_pickle=True, env="walker2d", grid_dims=(10, 10))
    assert back.spec.obs_dim == 17 and back.spec.action_dim == 6
    np.testing.assert_array_equal(back.obs_var, 1.0)


def test_pyribs_archive_pickle_and_csv(archive_files, small_archive):
    ga = load_archive(archive_files["pyribs"], trust_pickle=True)
    assert ga.grid == small_archive.grid  # pyribs archives record their grid
    csv = load_archive(archive_files["csv"], grid_dims=(10, 10))  # CSV needs no pickle
    for back in (ga, csv):
        order = np.argsort(back.cell_indices())
        ref = np.argsort(small_archive.cell_indices())
        np.testing.assert_array_equal(np.asarray(back.params)[order], small_archive.params[ref])
        np.testing.assert_array_equal(back.obs_mean[order], small_archive.obs_mean[ref])
        np.testing.assert_array_equal(back.traj_lengths[order], small_archive.traj_lengths[ref])


def test_pyribs_dataframe_pickle(tmp_path, small_archive):
    df = pyribs_grid_archive(small_archive).data(return_type="pandas")
    assert "measures_0" in df.columns and "obs_mean_0" in df.columns
    pd.DataFrame(df).to_pickle(tmp_path / "df.pkl")
    back = load_archive(tmp_path / "df.pkl", trust_pickle=True, grid_dims=(10, 10))
    assert len(back) == len(small_archive) and back.spec == small_archive.spec


def test_pickle_needs_explicit_trust(archive_files):
    with pytest.raises(UntrustedPickleError, match="--trust-pickle"):
        load_archive(archive_files["ppga"])


def test_untrusted_pickle_runs_no_code(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(Evil()))
    with pytest.raises(UntrustedPickleError):
        load_archive(path)
    assert not marker.exists()


# ------------------------------------------------------------------------------------- bad input
def test_truncated_native_file(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "t.safetensors")
    path.write_bytes(path.read_bytes()[:-1000])
    with pytest.raises(ArchiveError, match=r"t\.safetensors: file is truncated"):
        load_archive(path)


def test_corrupt_native_header(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "c.safetensors")
    raw = bytearray(path.read_bytes())
    raw[10:20] = b"\xff" * 10
    path.write_bytes(bytes(raw))
    with pytest.raises(ArchiveError, match=r"c\.safetensors: corrupt header"):
        load_archive(path)


def test_garbage_and_empty_files(tmp_path):
    (tmp_path / "g.safetensors").write_bytes(b"hello world, not an archive")
    with pytest.raises(ArchiveError, match="g.safetensors"):
        load_archive(tmp_path / "g.safetensors")
    (tmp_path / "e.pkl").write_bytes(b"")
    with pytest.raises(ArchiveError, match="e.pkl: file is empty"):
        load_archive(tmp_path / "e.pkl", trust_pickle=True)
    with pytest.raises(ArchiveError, match="no such file"):
        load_archive(tmp_path / "missing.safetensors")


def test_truncated_pickle(tmp_path, archive_files):
    path = tmp_path / "trunc.pkl"
    path.write_bytes(archive_files["ppga"].read_bytes()[:5000])
    with pytest.raises(ArchiveError, match=r"trunc\.pkl: cannot unpickle"):
        load_archive(path, trust_pickle=True, env="walker2d")


def test_missing_columns(tmp_path, small_archive):
    df = ppga_dataframe(small_archive).drop(columns=["objective"])
    df.to_pickle(tmp_path / "m.pkl")
    with pytest.raises(ArchiveError, match=r"m\.pkl: missing columns \['objective'\]"):
        load_archive(tmp_path / "m.pkl", trust_pickle=True, env="walker2d")


def test_solution_length_that_does_not_fit(tmp_path, small_archive):
    df = ppga_dataframe(small_archive).drop(columns=["solution_19595"])
    df.to_pickle(tmp_path / "s.pkl")
    with pytest.raises(ArchiveError, match=r"s\.pkl: a solution of length 19595 does not fit"):
        load_archive(tmp_path / "s.pkl", trust_pickle=True, env="walker2d")


def test_nan_values_rejected_or_dropped(tmp_path, small_archive):
    a = small_archive.select(range(len(small_archive)))
    a.params[3, 10] = np.nan
    a.objectives[7] = np.inf
    path = save_archive(a, tmp_path / "nan.safetensors")
    with pytest.raises(ArchiveError, match=r"nan\.safetensors: 2 elite\(s\) have NaN or Inf"):
        load_archive(path)
    with pytest.warns(UserWarning, match="dropping 2"):
        kept = load_archive(path, nonfinite="drop")
    assert len(kept) == len(a) - 2 and np.isfinite(kept.params).all()


def test_measures_outside_bounds(tmp_path, small_archive):
    a = small_archive.select(range(len(small_archive)))
    a.measures[2] = [1.5, 0.5]
    with pytest.raises(ArchiveError, match="outside the grid bounds"):
        load_archive(save_archive(a, tmp_path / "o.safetensors"))


def test_empty_archive(tmp_path, small_archive):
    with pytest.raises(ArchiveError, match="empty"):
        load_archive(save_archive(small_archive.select([]), tmp_path / "empty.safetensors"))


def test_wrong_shapes_are_refused(small_archive):
    with pytest.raises(ArchiveError, match="obs_mean has shape"):
        Archive(
            params=small_archive.params,
            measures=small_archive.measures,
            objectives=small_archive.objectives,
            obs_mean=small_archive.obs_mean[:, :3],
            obs_var=small_archive.obs_var,
            spec=small_archive.spec,
            grid=small_archive.grid,
        )


def test_compressed_storage_is_lossless_smaller_and_standard_safetensors(tmp_path, small_archive):
    from safetensors import safe_open

    # Elites of one archive share each parameter's scale: what the parameter-major byte planes exploit.
    rng = np.random.default_rng(0)
    a = small_archive.select(range(len(small_archive)))
    a.params = (rng.normal(size=a.params.shape[1]) * (1 + 0.01 * rng.normal(size=a.params.shape))).astype(np.float32)
    plain = save_archive(a, tmp_path / "plain.safetensors", param_dtype="float16")
    packed = save_archive(a, tmp_path / "packed.safetensors", param_dtype="float16", compress=True)
    back = load_archive(packed)
    np.testing.assert_array_equal(back.params, load_archive(plain).params)  # bit-exact float16
    assert back.params.dtype == np.float32 and back.params.flags.writeable
    assert back.labels == a.labels and back.grid == a.grid and back.metadata == a.metadata
    assert packed.stat().st_size < 0.9 * plain.stat().st_size
    with safe_open(str(packed), framework="np") as f:  # still readable by any safetensors reader
        assert f.metadata()["format_version"] == "2"
        assert f.get_tensor("params.lzma").dtype == np.uint8
    # float32 storage round-trips exactly too
    back32 = load_archive(save_archive(a, tmp_path / "p32.safetensors", compress=True))
    np.testing.assert_array_equal(back32.params, a.params)


def test_corrupt_compressed_parameters_name_the_file(tmp_path, small_archive):
    path = save_archive(small_archive, tmp_path / "z.safetensors", compress=True)
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    begin, end = json.loads(raw[8 : 8 + n])["params.lzma"]["data_offsets"]
    middle = 8 + n + (begin + end) // 2
    raw[middle : middle + 16] = bytes(16)  # inside the xz stream
    path.write_bytes(bytes(raw))
    with pytest.raises(ArchiveError, match=r"z\.safetensors: compressed parameters"):
        load_archive(path)


# -------------------------------------------------------------------------- the recorded env fits the policies
def test_recorded_env_must_fit_the_policies_on_read(tmp_path, small_archive):
    import dataclasses

    from lightning_pdiff.archive import EnvInfo

    def saved(env: EnvInfo, name: str):
        return save_archive(dataclasses.replace(small_archive, env=env), tmp_path / name)

    # walker2d-shaped elites (17 obs, 6 actions, 2 measures) recorded as walker2d and as halfcheetah: both fit.
    assert load_archive(saved(EnvInfo("halfcheetah"), "c.safetensors")).env.name == "halfcheetah"
    for env, sizes in (("hopper", "obs 11, act 3, 1 measure"), ("ant", "obs 27, act 8, 4 measures"),
                       ("humanoid", "obs 244, act 17, 2 measures")):
        path = saved(EnvInfo(env), f"{env}.safetensors")
        with pytest.raises(ArchiveError, match=rf"{path}: records env {env}, .*obs 17, act 6, 2 measures.*{sizes}"):
            load_archive(path)
    # Brax v1 (PPGA) halfcheetah observes 18 numbers, not 17.
    with pytest.raises(ArchiveError, match=r"halfcheetah \(Brax v1\) has obs 18"):
        load_archive(saved(EnvInfo("halfcheetah", "brax-v1"), "v1.safetensors"))
    # An archive that records no env, or one the table does not know, is not checked.
    assert load_archive(saved(None, "none.safetensors")).env is None
    assert load_archive(saved(EnvInfo("walker3d"), "w3.safetensors")).env.name == "walker3d"


def test_env_hint_of_a_ppga_pickle_is_checked_too(tmp_path, small_archive):
    ppga_dataframe(small_archive).to_pickle(tmp_path / "p.pkl")
    with pytest.raises(ArchiveError, match=r"p\.pkl: records env ant \(Brax v1\)"):
        load_archive(tmp_path / "p.pkl", trust_pickle=True, env="ant", grid_dims=(10, 10))
