"""Rebuild the QDax fixtures of tests/test_qdax.py with QDax itself.

Made with qdax 0.4.1, jax 0.4.28, jaxlib 0.4.28, flax 0.8.5, numpy 1.26.4 (QDax 0.4.1's pinned requirements) and
mujoco 3.1.6, on CPU, in a virtual environment of its own (QDax 0.4 needs jax 0.4.28, the project's lock has a newer
jax; the newest mujoco, which brax 0.10.4 would pull in, does not import with jax 0.4.28)::

    python3 -m venv /tmp/qdaxenv
    /tmp/qdaxenv/bin/pip install qdax==0.4.1 brax==0.10.4 chex==0.1.86 flax==0.8.5 jax==0.4.28 jaxlib==0.4.28 \
        jumanji==0.3.1 numpy==1.26.4 optax==0.1.9 scikit-learn==1.5.1 scipy==1.10.1 tensorflow-probability==0.24.0 \
        mujoco==3.1.6 mujoco-mjx==3.1.6
    JAX_PLATFORMS=cpu /tmp/qdaxenv/bin/python tests/data/qdax/make.py

It writes, next to itself:

- ``v04/``: ``MapElitesRepertoire.save("v04/")``, QDax 0.4's four ``.npy`` files, of a repertoire on a 3x2
  Euclidean grid (``compute_euclidean_centroids``) holding 5 random QDax MLP policies with walker2d's sizes (obs
  17, act 6) and 11 hidden layers of width 3, so that flax names them ``Dense_0`` .. ``Dense_11`` (``Dense_10``
  sorts before ``Dense_2``), ReLU (the MLP's default activation), no final activation;
  every parameter of every policy is flax's initialisation plus Gaussian noise, so biases are not zero;
- ``cvt.npz``: the fields of a repertoire on 8 CVT centroids (``compute_cvt_centroids``) holding 6 policies with
  hidden widths (5, 4) and tanh, stored as a QDax 0.5 user would (``numpy.savez``, fitnesses ``(cells, 1)`` as in
  QDax 0.5's repertoire, genotypes ravelled with ``ravel_pytree``);
- ``reference.npz``: observations and the actions that flax's ``MLP.apply`` gives each cell's policy for them.

The fitnesses and descriptors are random numbers: the files test how a repertoire is stored, not a QD run. Every
value comes from fixed PRNG keys, so a rerun with the same versions writes the same arrays.
"""

from __future__ import annotations

import sys
from pathlib import Path

import flax
import jax
import jax.numpy as jnp
import numpy as np
import qdax
from jax.flatten_util import ravel_pytree
from qdax.core.containers.mapelites_repertoire import (
    MapElitesRepertoire,
    compute_cvt_centroids,
    compute_euclidean_centroids,
)
from qdax.core.neuroevolution.networks.networks import MLP

OBS, ACT = 17, 6


def policies(network: MLP, key: jax.Array, n: int, sigma: float = 0.3):
    """``n`` parameter pytrees of ``network``, batched on the first axis: flax's initialisation plus Gaussian noise
    of ``sigma`` on every leaf (as a mutation would add), so that no bias is zero."""
    k_init, k_noise = jax.random.split(key)
    params = jax.vmap(lambda k: network.init(k, jnp.zeros((OBS,))))(jax.random.split(k_init, n))
    leaves, tree = jax.tree_util.tree_flatten(params)
    noise = [sigma * jax.random.normal(k, x.shape) for k, x in zip(jax.random.split(k_noise, len(leaves)), leaves)]
    return jax.tree_util.tree_unflatten(tree, [x + e for x, e in zip(leaves, noise)])


def cell_actions(network: MLP, repertoire: MapElitesRepertoire, obs: jax.Array) -> np.ndarray:
    """``(cells, len(obs), ACT)``: flax's forward pass of every cell's genotype."""
    return np.asarray(jax.vmap(lambda p: network.apply(p, obs))(repertoire.genotypes))


def main(out: Path) -> None:
    print(f"qdax {qdax.__version__}, jax {jax.__version__}, flax {flax.__version__}, numpy {np.__version__}")
    key = jax.random.PRNGKey(0)
    k_obs, k_a, k_fa, k_da, k_b, k_fb, k_db, k_cvt = jax.random.split(key, 8)
    obs = jax.random.normal(k_obs, (4, OBS))

    # Unit-variance kernels keep the signal alive through 11 narrow ReLU layers.
    deep = MLP(layer_sizes=(3,) * 11 + (ACT,), kernel_init=jax.nn.initializers.normal(1.0), final_activation=None)
    centroids = compute_euclidean_centroids((3, 2), minval=0.0, maxval=1.0)
    genotypes = policies(deep, k_a, 5)
    fitnesses = jax.random.uniform(k_fa, (5,), minval=-10.0, maxval=100.0)
    descriptors = jax.random.uniform(k_da, (5, 2))
    grid = MapElitesRepertoire.init(genotypes, fitnesses, descriptors, centroids)
    (out / "v04").mkdir(parents=True, exist_ok=True)
    grid.save(str(out / "v04") + "/")

    shallow = MLP(layer_sizes=(5, 4, ACT), activation=jnp.tanh, kernel_init=jax.nn.initializers.lecun_uniform())
    cvt, _ = compute_cvt_centroids(2, 500, 8, minval=0.0, maxval=1.0, random_key=k_cvt)
    genotypes = policies(shallow, k_b, 6)
    fitnesses = jax.random.uniform(k_fb, (6,), minval=-10.0, maxval=100.0)
    descriptors = jax.random.uniform(k_db, (6, 2))
    unstructured = MapElitesRepertoire.init(genotypes, fitnesses, descriptors, cvt)
    flat = jax.vmap(lambda g: ravel_pytree(g)[0])(unstructured.genotypes)
    np.savez(out / "cvt.npz", genotypes=np.asarray(flat), fitnesses=np.asarray(unstructured.fitnesses)[:, None],
             descriptors=np.asarray(unstructured.descriptors), centroids=np.asarray(unstructured.centroids))

    np.savez(out / "reference.npz", obs=np.asarray(obs), v04_actions=cell_actions(deep, grid, obs),
             cvt_actions=cell_actions(shallow, unstructured, obs),
             versions=np.array([f"qdax {qdax.__version__}", f"jax {jax.__version__}", f"flax {flax.__version__}"]))
    print(f"wrote {out}: v04/ ({int(jnp.sum(grid.fitnesses > -jnp.inf))} of 6 cells filled), cvt.npz "
          f"({int(jnp.sum(unstructured.fitnesses > -jnp.inf))} of 8), reference.npz")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)
