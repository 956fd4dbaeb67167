"""QDax repertoires: files QDax itself wrote, read through ``load_archive``, ``pdiff archive`` and the data modules.

The fixtures in tests/data/qdax/ were written by QDax 0.4.1 (jax 0.4.28, flax 0.8.5) with
tests/data/qdax/make.py: ``v04/`` is ``MapElitesRepertoire.save`` (a 3x2 Euclidean grid, 3 of 6 cells filled,
an MLP of 11 hidden layers of width 3 with ReLU, so flax's ``Dense_10`` and ``Dense_11`` exist), ``cvt.npz`` the
fields of a CVT repertoire (4 of 8 cells, hidden (5, 4) with tanh) saved with ``numpy.savez`` as a QDax 0.5 user
would, and ``reference.npz`` the actions flax's ``MLP.apply`` gives each cell's policy on four observations.
The bad inputs are copies of those files, broken in one way each.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import ArchiveError, load_archive
from lightning_pdiff.archive.qdax import flax_mlp_leaves, genotype_permutation
from lightning_pdiff.cli.main import main

DATA = Path(__file__).parent / "data" / "qdax"
V04 = DATA / "v04"
CVT = DATA / "cvt.npz"
DEEP = ["--hidden-sizes", *["3"] * 11, "--activation", "relu", "--final-activation", "none"]
SHALLOW = ["--hidden-sizes", "5", "4", "--activation", "tanh", "--final-activation", "none"]
DEEP_KW = dict(env="walker2d", hidden_sizes=(3,) * 11, activation="relu", final_activation="none")
SHALLOW_KW = dict(env="walker2d", hidden_sizes=(5, 4), activation="tanh", final_activation="none")


def refused(capsys, argv: list[str]) -> str:
    """``pdiff ARGV`` exits 2 with one ``pdiff: error:`` line on stderr and no traceback; returns the line."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1 and lines[0].startswith("pdiff: error: ") and "Traceback" not in err, err
    return lines[0]


def copy_v04(tmp_path: Path) -> Path:
    dst = tmp_path / "rep"
    shutil.copytree(V04, dst)
    return dst


# ------------------------------------------------------------------------------------------ what QDax wrote
def test_the_four_files_qdax_saved_are_its_filled_cells():
    fitnesses = np.load(V04 / "fitnesses.npy")
    descriptors = np.load(V04 / "descriptors.npy")
    centroids = np.load(V04 / "centroids.npy")
    filled = np.flatnonzero(fitnesses > -np.inf)
    archive = load_archive(V04, **DEEP_KW)

    assert len(archive) == len(filled) == 3 and len(fitnesses) == 6  # QDax's -inf marks the empty cells
    np.testing.assert_array_equal(archive.extras["qdax_cell"], filled)
    np.testing.assert_array_equal(archive.objectives, fitnesses[filled])
    np.testing.assert_array_equal(archive.measures, descriptors[filled])
    spec = archive.spec
    assert (spec.obs_dim, spec.action_dim, spec.hidden_sizes) == (17, 6, (3,) * 11)
    assert spec.activation == "relu" and not spec.has_logstd
    # QDax 0.4's envs are Brax v1's; no observation normaliser (the identity).
    assert (archive.env.name, archive.env.backend, archive.env.episode_length) == ("walker2d", "brax-v1", 1000)
    assert (archive.obs_mean == 0).all() and (archive.obs_var == 1).all()
    # compute_euclidean_centroids((3, 2), 0, 1): the grid is QDax's own, and each elite's cell of it is the cell
    # whose centroid QDax filed it under.
    assert (archive.grid.dims, archive.grid.lower, archive.grid.upper) == ((3, 2), (0.0, 0.0), (1.0, 1.0))
    idx = np.stack(np.unravel_index(archive.cell_indices(), archive.grid.dims), axis=1)
    centres = (idx + 0.5) / np.asarray(archive.grid.dims)
    np.testing.assert_allclose(centres, centroids[filled], atol=1e-6)
    assert archive.metadata["qdax"]["tessellation"] == "euclidean grid 3x2"


@pytest.mark.parametrize("form", ["folder", "folder/", "prefix", "one file"])
def test_the_folder_the_save_prefix_or_any_of_the_files_name_the_same_repertoire(tmp_path, form):
    """``repertoire.save(path)`` writes ``path + "genotypes.npy"``: a folder ("runs/x/") or a prefix ("runs/x_")."""
    prefixed = tmp_path / "run"
    prefixed.mkdir()
    for f in V04.iterdir():
        shutil.copy(f, prefixed / f"me_{f.name}")
    path = {"folder": str(V04), "folder/": f"{V04}/", "prefix": str(prefixed / "me_"),
            "one file": str(prefixed / "me_descriptors.npy")}[form]
    assert load_archive(path, **DEEP_KW).content_sha256() == load_archive(V04, **DEEP_KW).content_sha256()


def test_the_npz_of_a_qdax_05_user_reads_with_its_cvt(tmp_path):
    with np.load(CVT) as f:
        fitnesses, descriptors = f["fitnesses"], f["descriptors"]
    assert fitnesses.shape == (8, 1)  # QDax 0.5's repertoire keeps (cells, 1)
    filled = np.flatnonzero(fitnesses[:, 0] > -np.inf)
    archive = load_archive(CVT, **SHALLOW_KW)
    assert len(archive) == len(filled) == 4
    np.testing.assert_array_equal(archive.objectives, fitnesses[filled, 0])
    np.testing.assert_array_equal(archive.measures, descriptors[filled])
    assert archive.env.backend == "spring"  # QDax 0.5's create() default
    # CVT centroids are no grid: the env's default grid over the unit box (feet-contact descriptors lie in it)
    assert (archive.grid.dims, archive.grid.lower, archive.grid.upper) == ((50, 50), (0.0, 0.0), (1.0, 1.0))
    assert archive.metadata["qdax"]["tessellation"].startswith("cvt; walker2d's default grid 50x50")
    stated = load_archive(CVT, grid_dims=(4, 4), **SHALLOW_KW)
    assert stated.grid.dims == (4, 4) and stated.content_sha256() != archive.content_sha256()


def test_descriptors_outside_the_unit_box_get_the_box_around_them(tmp_path):
    """QDax's xy-position descriptors (e.g. ant_omni's [-30, 30]) are not fractions: the grid spans what is there."""
    with np.load(CVT) as f:
        fields = dict(f)
    fields["descriptors"] = fields["descriptors"] * 60 - 30
    fields["centroids"] = fields["centroids"] * 60 - 30
    path = tmp_path / "xy.npz"
    np.savez(path, **fields)
    archive = load_archive(path, grid_dims=(10, 10), **SHALLOW_KW)
    points = np.concatenate([fields["centroids"], fields["descriptors"][fields["fitnesses"][:, 0] > -np.inf]])
    np.testing.assert_allclose(archive.grid.lower, points.min(0), rtol=1e-6)
    np.testing.assert_allclose(archive.grid.upper, points.max(0), rtol=1e-6)


# ------------------------------------------------------------------------------------- the parameter order
def numpy_qdax_mlp(genotype: np.ndarray, layer_sizes: list[int], activation, obs: np.ndarray) -> np.ndarray:
    """QDax's MLP in numpy, from a ravelled genotype: the leaves of ``{"params": {"Dense_i": {"bias", "kernel"}}}``
    in ``ravel_pytree``'s order (keys sorted as strings), kernels ``(in, out)``, no final activation."""
    names = sorted(f"Dense_{i}" for i in range(len(layer_sizes) - 1))
    leaves, start = {}, 0
    for name in names:
        i = int(name.split("_")[1])
        for leaf, shape in (("bias", (layer_sizes[i + 1],)), ("kernel", (layer_sizes[i], layer_sizes[i + 1]))):
            size = int(np.prod(shape))
            leaves[name, leaf] = genotype[start:start + size].reshape(shape)
            start += size
    assert start == len(genotype)
    h = obs.astype(np.float64)
    for i in range(len(layer_sizes) - 1):
        h = h @ leaves[f"Dense_{i}", "kernel"] + leaves[f"Dense_{i}", "bias"]
        if i < len(layer_sizes) - 2:
            h = activation(h)
    return h


def test_flax_orders_dense_10_before_dense_2_and_bias_before_kernel(tiny_spec):
    from lightning_pdiff.archive import PolicySpec

    spec = PolicySpec(4, 2, (3,) * 11, "relu", has_logstd=False)
    paths = [p for p, _ in flax_mlp_leaves(spec)]
    assert paths[:6] == ["params/Dense_0/bias", "params/Dense_0/kernel", "params/Dense_1/bias",
                         "params/Dense_1/kernel", "params/Dense_10/bias", "params/Dense_10/kernel"]
    assert paths[8] == "params/Dense_2/bias"
    perm = genotype_permutation(spec)
    assert sorted(perm.tolist()) == list(range(spec.num_params))  # a permutation: no value lost or repeated
    with pytest.raises(ValueError, match="actor_logstd"):
        genotype_permutation(tiny_spec)


@pytest.mark.parametrize("name", ["v04", "cvt"])
def test_the_projects_actors_act_as_flax_and_a_numpy_qdax_mlp_do(name):
    """The same policy through QDax's flax MLP (actions recorded by make.py), a numpy MLP unravelled in QDax's
    order, the project's torch actor and the JAX forward pass the rollouts use."""
    import jax.numpy as jnp

    from lightning_pdiff.evaluation.evaluator import mlp_layers, mlp_mean_action

    path, kw = (V04, DEEP_KW) if name == "v04" else (CVT, SHALLOW_KW)
    archive = load_archive(path, **kw)
    reference = np.load(DATA / "reference.npz")
    obs = reference["obs"]
    flax_actions = reference[f"{name}_actions"][archive.extras["qdax_cell"]]
    if name == "v04":
        genotypes = np.load(V04 / "genotypes.npy")
    else:
        genotypes = np.load(CVT)["genotypes"]
    act = np.tanh if archive.spec.activation == "tanh" else (lambda x: np.maximum(x, 0.0))
    sizes = list(archive.spec.layer_sizes)

    torch_actions = archive.spec.actions(
        torch.from_numpy(archive.params), torch.from_numpy(obs).expand(len(archive), *obs.shape)).numpy()
    module = archive.spec.build_actor()
    for j, cell in enumerate(archive.extras["qdax_cell"]):
        reference_actions = numpy_qdax_mlp(genotypes[cell], sizes, act, obs)
        np.testing.assert_allclose(reference_actions, flax_actions[j], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(torch_actions[j], reference_actions, rtol=1e-5, atol=1e-6)
        torch.nn.utils.vector_to_parameters(torch.from_numpy(archive.params[j]), module.parameters())
        with torch.no_grad():
            np.testing.assert_allclose(module(torch.from_numpy(obs)).numpy(), reference_actions, rtol=1e-5, atol=1e-6)
        _, layers = mlp_layers(archive.spec, jnp.asarray(archive.params[j]))
        rollout = np.asarray(mlp_mean_action(layers, archive.spec.activation, jnp.asarray(obs)))
        np.testing.assert_allclose(rollout, reference_actions, rtol=1e-5, atol=1e-6)
    # The comparison is not between zeros, and a bias put in a kernel's place would show.
    assert np.abs(flax_actions).max(axis=(1, 2)).min() > 0.1
    assert all((archive.params[:, t.start:t.stop] != 0).all() for t in archive.spec.tensors if t.kind == "bias")


# ------------------------------------------------------------------------------------------ the commands
def test_info_and_convert_read_the_repertoire(tmp_path, capsys):
    import json

    assert main(["archive", "info", str(V04), "--env", "walker2d", *DEEP, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["num_elites"], info["grid_dims"], info["activation"]) == (3, [3, 2], "relu")
    assert info["file_bytes"] == sum(f.stat().st_size for f in V04.iterdir())
    dst = tmp_path / "qdax.safetensors"
    assert main(["archive", "convert", str(CVT), str(dst), "--env", "walker2d", *SHALLOW]) == 0
    native = load_archive(dst)  # the native file records the spec, the env and the grid: no options needed
    original = load_archive(CVT, **SHALLOW_KW)
    assert native.content_sha256() == original.content_sha256()
    assert native.metadata["source_format"] == "qdax-npz"


def test_the_data_modules_read_it_through_the_normal_loader():
    from lightning_pdiff.data import PolicyDataModule

    dm = PolicyDataModule(str(CVT), batch_size=2, val_fraction=0.25, env="walker2d", policy_hidden_sizes=[5, 4],
                          policy_activation="tanh", policy_final_activation="none")
    assert dm.policy_spec == load_archive(CVT, **SHALLOW_KW).spec and dm.env_info.name == "walker2d"
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    np.testing.assert_array_equal(batch["params"].numpy(), dm.archive.params[batch["index"].numpy()])
    with pytest.raises(ArchiveError, match="does not record its network"):
        PolicyDataModule(str(CVT), env="walker2d")
    # `pdiff fit` merges the data module's hparams with the model's, whose policy sizes the archive sets: a
    # shared name with another value ([5, 4] against (5, 4)) would stop the fit before its first step.
    from lightning_pdiff.cli.lightning import DATA_LINKS

    assert not set(dm.hparams) & set(DATA_LINKS)


# ---------------------------------------------------------------------------------------------- bad input
def test_a_missing_file_is_named(tmp_path, capsys):
    rep = copy_v04(tmp_path)
    (rep / "centroids.npy").unlink()
    line = refused(capsys, ["archive", "info", str(rep), "--env", "walker2d", *DEEP])
    assert line.startswith(f"pdiff: error: {rep / 'centroids.npy'}: no such file")


@pytest.mark.parametrize("field", ["fitnesses", "descriptors", "centroids"])
def test_rows_that_disagree_are_named(tmp_path, capsys, field):
    rep = copy_v04(tmp_path)
    np.save(rep / f"{field}.npy", np.load(rep / f"{field}.npy")[:-1])
    line = refused(capsys, ["archive", "info", str(rep), "--env", "walker2d", *DEEP])
    assert line.startswith(f"pdiff: error: {rep / f'{field}.npy'}: 5 rows, but {rep / 'genotypes.npy'} has 6")


def test_genotypes_that_do_not_fit_the_stated_network_are_named(capsys):
    line = refused(capsys, ["archive", "info", str(V04), "--env", "walker2d", "--hidden-sizes", "64", "64",
                            "--activation", "relu", "--final-activation", "none"])
    assert line.startswith(f"pdiff: error: {V04 / 'genotypes.npy'}: genotypes have 198 values per cell, but ")
    assert "hidden 64x64" in line and "has 5702" in line
    line = refused(capsys, ["archive", "info", str(CVT), "--env", "ant", *SHALLOW])
    assert line.startswith(f"pdiff: error: {CVT}[genotypes]: ") and "fit halfcheetah and walker2d" in line


def test_the_network_and_the_env_must_be_stated(capsys):
    line = refused(capsys, ["archive", "info", str(V04), "--env", "walker2d"])
    assert "does not record its network" in line and "--hidden-sizes, --activation, --final-activation" in line
    line = refused(capsys, ["archive", "info", str(CVT), *SHALLOW])
    assert line.startswith(f"pdiff: error: {CVT}[genotypes]: a QDax repertoire does not record its env; pass --env")
    assert "fit the sizes of halfcheetah and walker2d" in line


def test_a_final_tanh_is_refused(tmp_path, capsys):
    out = tmp_path / "out.safetensors"
    line = refused(capsys, ["archive", "convert", str(CVT), str(out), "--env", "walker2d",
                            "--hidden-sizes", "5", "4", "--activation", "tanh", "--final-activation", "tanh"])
    assert "final_activation=tanh cannot be read" in line and "tanh(x) is not clip(x)" in line
    assert not out.exists()


def test_broken_npz_files_are_named(tmp_path, capsys):
    with np.load(CVT) as f:
        fields = dict(f)
    no_descriptors = tmp_path / "a.npz"
    np.savez(no_descriptors, **{k: v for k, v in fields.items() if k != "descriptors"})
    line = refused(capsys, ["archive", "info", str(no_descriptors), "--env", "walker2d", *SHALLOW])
    assert line.startswith(f"pdiff: error: {no_descriptors}: no descriptors in the .npz")
    objects = tmp_path / "b.npz"
    np.savez(objects, **{**fields, "genotypes": np.array([{"params": 1}], dtype=object)})
    line = refused(capsys, ["archive", "info", str(objects), "--env", "walker2d", *SHALLOW])
    assert line.startswith(f"pdiff: error: {objects}: cannot read") and "pickle" in line  # never unpickled
    cut = tmp_path / "c.npz"
    cut.write_bytes(CVT.read_bytes()[:1000])
    line = refused(capsys, ["archive", "info", str(cut), "--env", "walker2d", *SHALLOW])
    assert line.startswith(f"pdiff: error: {cut}: cannot read as an .npz")


def test_a_truncated_npy_is_named(tmp_path, capsys):
    rep = copy_v04(tmp_path)
    data = (rep / "genotypes.npy").read_bytes()
    (rep / "genotypes.npy").write_bytes(data[: len(data) // 2])
    line = refused(capsys, ["archive", "info", str(rep), "--env", "walker2d", *DEEP])
    assert line.startswith(f"pdiff: error: {rep / 'genotypes.npy'}: cannot read as a .npy array")


def test_an_all_empty_repertoire_is_refused(tmp_path, capsys):
    rep = copy_v04(tmp_path)
    np.save(rep / "fitnesses.npy", np.full(6, -np.inf, np.float32))
    line = refused(capsys, ["archive", "info", str(rep), "--env", "walker2d", *DEEP])
    assert line == f"pdiff: error: {rep / 'fitnesses.npy'}: every cell is empty (all fitnesses are -inf)"
