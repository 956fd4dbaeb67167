"""A repertoire made by QDax 0.5 on walker2d_uni, read by the project and replayed in its own evaluator.

QDax is not in the lock. QDax 0.5.0 runs on the lock's jax, flax and brax when installed beside them without its
other dependencies (chex and toolz are the ones its MAP-Elites path imports)::

    .venv/bin/pip install --no-deps --target /tmp/qdax05 qdax==0.5.0 chex toolz
    PYTHONPATH=/tmp/qdax05 JAX_PLATFORMS=cpu .venv/bin/python benchmarks/qdax_replay.py --out /tmp/qdax_me.npz

It runs QDax's MAP-Elites (Iso+LineDD, QDax's ``walker2d_uni`` task on Brax's ``spring`` pipeline, random resets)
with a QDax ``MLP`` of ReLU hidden layers and no final activation, stores the repertoire's fields in an ``.npz`` as a
QDax 0.5 user would, reads it with :func:`lightning_pdiff.archive.load_archive` and rolls every elite out with
:class:`lightning_pdiff.evaluation.evaluator.Evaluator` (its own reset keys, ``--episodes`` episodes). It prints,
per elite and in summary, QDax's fitness and feet-contact descriptors beside the project's return and measures:
the two agree when the reader's parameter order, the env and the measure are the same as QDax's, up to the
difference of the reset states.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def make_repertoire(out: Path, hidden: tuple[int, ...], grid: int, iterations: int, batch: int, steps: int,
                    seed: int) -> None:
    """QDax's MAP-Elites on walker2d_uni; the fields saved with ``numpy.savez``."""
    import jax
    import jax.numpy as jnp
    import qdax.tasks.brax.v2 as environments
    from jax.flatten_util import ravel_pytree
    from qdax.core.containers.mapelites_repertoire import compute_euclidean_centroids
    from qdax.core.emitters.mutation_operators import isoline_variation
    from qdax.core.emitters.standard_emitters import MixingEmitter
    from qdax.core.map_elites import MAPElites
    from qdax.core.neuroevolution.networks.networks import MLP
    from qdax.tasks.brax.v2.env_creators import create_brax_scoring_fn
    from qdax.utils.metrics import default_qd_metrics

    key = jax.random.PRNGKey(seed)
    env = environments.create("walker2d_uni", episode_length=steps, backend="spring")
    network = MLP(layer_sizes=hidden + (env.action_size,), kernel_init=jax.nn.initializers.lecun_uniform(),
                  final_activation=None)
    key, k_init, k_score = jax.random.split(key, 3)
    genotypes = jax.vmap(network.init, in_axes=(0, None))(jax.random.split(k_init, batch),
                                                           jnp.zeros(env.observation_size))
    scoring = create_brax_scoring_fn(env, network, environments.descriptor_extractor["walker2d_uni"], k_score,
                                     episode_length=steps, deterministic=False)
    emitter = MixingEmitter(mutation_fn=None,
                            variation_fn=lambda a, b, k: isoline_variation(a, b, k, iso_sigma=0.005, line_sigma=0.05),
                            variation_percentage=1.0, batch_size=batch)
    offset = environments.reward_offset["walker2d_uni"] * steps
    me = MAPElites(scoring_function=scoring, emitter=emitter,
                   metrics_function=lambda r: default_qd_metrics(r, offset))
    centroids = compute_euclidean_centroids((grid, grid), minval=0.0, maxval=1.0)
    key, k = jax.random.split(key)
    t0 = time.perf_counter()
    repertoire, emitter_state, _ = me.init(genotypes, centroids, k)
    update = jax.jit(me.update)
    for _ in range(iterations):
        key, k = jax.random.split(key)
        repertoire, emitter_state, metrics = update(repertoire, emitter_state, k)
    flat = jax.vmap(lambda g: ravel_pytree(g)[0])(repertoire.genotypes)
    from lightning_pdiff.archive.files import atomic_writer

    with atomic_writer(out) as f:
        np.savez(f, genotypes=np.asarray(flat), fitnesses=np.asarray(repertoire.fitnesses),
                 descriptors=np.asarray(repertoire.descriptors), centroids=np.asarray(repertoire.centroids))
    filled = int(np.sum(np.asarray(repertoire.fitnesses) > -np.inf))
    print(f"QDax MAP-Elites: {filled} of {grid * grid} cells after {iterations} iterations of {batch}, "
          f"{time.perf_counter() - t0:.0f} s; wrote {out}")


def replay(path: Path, hidden: tuple[int, ...], steps: int, episodes: int) -> None:
    """Read the repertoire with the project and roll every elite out in the project's evaluator."""
    from lightning_pdiff.archive import load_archive
    from lightning_pdiff.evaluation.evaluator import Evaluator

    archive = load_archive(path, env="walker2d", episode_length=steps, hidden_sizes=hidden, activation="relu",
                           final_activation="none")
    evaluator = Evaluator("walker2d", archive.spec, len(archive), episodes, episode_length=steps, backend="spring")
    t0 = time.perf_counter()
    result = evaluator.evaluate(archive.params, archive.obs_mean, archive.obs_var, seed=0)
    print(f"project: {len(archive)} elites ({archive.spec.describe()}), {episodes} episodes of {steps} steps each, "
          f"{time.perf_counter() - t0:.0f} s with the compile")
    qdax_f, ours_f = np.asarray(archive.objectives, np.float64), result.objectives
    qdax_m, ours_m = np.asarray(archive.measures, np.float64), result.measures
    print("cell   QDax fitness  project return   QDax descriptors   project measures")
    for j, cell in enumerate(archive.extras["qdax_cell"]):
        print(f"{cell:4d}   {qdax_f[j]:12.2f}  {ours_f[j]:14.2f}   {qdax_m[j, 0]:.3f} {qdax_m[j, 1]:.3f}        "
              f"{ours_m[j, 0]:.3f} {ours_m[j, 1]:.3f}")
    r = np.corrcoef(qdax_f, ours_f)[0, 1]
    print(f"return: Pearson r {r:.3f}, median |QDax - project| {np.median(np.abs(qdax_f - ours_f)):.2f} "
          f"(median |QDax fitness| {np.median(np.abs(qdax_f)):.2f})")
    print(f"measures: median |QDax - project| {np.median(np.abs(qdax_m - ours_m)):.3f}; same grid cell for "
          f"{np.mean(archive.grid.cell_index(qdax_m) == archive.grid.cell_index(ours_m)):.0%} of the elites")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="the .npz to write (and read back)")
    p.add_argument("--hidden", type=int, nargs="+", default=[8, 8])
    p.add_argument("--grid", type=int, default=5, help="cells per descriptor")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=100, help="episode length")
    p.add_argument("--episodes", type=int, default=8, help="the project's replay episodes per elite")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    make_repertoire(args.out, tuple(args.hidden), args.grid, args.iterations, args.batch, args.steps, args.seed)
    replay(args.out, tuple(args.hidden), args.steps, args.episodes)


if __name__ == "__main__":
    main()
