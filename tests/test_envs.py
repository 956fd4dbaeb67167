"""Feet-contact env registry and the archive-fit check, against the installed Brax."""

from __future__ import annotations

import types

import jax.numpy as jnp
import numpy as np
import pytest

from lightning_pdiff.archive.archive import ENV_SHAPES, Archive, ArchiveError, EnvInfo, GridSpec
from lightning_pdiff.archive.spec import PolicySpec
from lightning_pdiff.envs import ENV_SPECS, check_archive_fits, check_backend, foot_contact, get_env_spec, make_env

EXPECTED_MEASURE_DIMS = {"walker2d": 2, "halfcheetah": 2, "hopper": 1, "humanoid": 2, "ant": 4}


def test_registry_has_the_five_envs_with_their_measure_sizes() -> None:
    assert {name: spec.measure_dim for name, spec in ENV_SPECS.items()} == EXPECTED_MEASURE_DIMS


@pytest.mark.parametrize("name", sorted(EXPECTED_MEASURE_DIMS))
def test_spec_matches_the_real_env(name: str) -> None:
    """Obs/action sizes and feet links agree with the Brax system; every foot can touch the floor."""
    spec = get_env_spec(name)
    env = make_env(name)
    assert (env.obs_dim, env.action_dim) == (spec.obs_dim, spec.action_dim)
    # The table archives are checked against on read, without Brax.
    assert ENV_SHAPES[name] == (env.obs_dim, env.action_dim, env.measure_dim)
    sys = env.brax_env.sys
    assert tuple(sys.link_names[i] for i in spec.feet) == spec.foot_names
    # Links whose geoms collide with the floor (world body 0); MuJoCo body i is Brax link i - 1.
    floor = int(np.flatnonzero(np.asarray(sys.geom_bodyid) == 0)[0])
    collides = (np.asarray(sys.geom_contype) & int(sys.geom_conaffinity[floor])) != 0
    floor_links = set((np.asarray(sys.geom_bodyid)[collides] - 1).tolist())
    assert set(spec.feet) <= floor_links
    if name == "ant":
        # Unnamed links: the feet are the lower legs, children of the aux_i hip links.
        parents = [sys.link_names[sys.link_parents[i]] for i in spec.feet]
        assert parents == ["aux_1", "aux_2", "aux_3", "aux_4"]


def test_obs_dim_does_not_run_an_eager_reset() -> None:
    # Brax's `observation_size` steps the physics op by op (tens of seconds on CPU); ours uses shapes only.
    env = make_env("hopper")
    assert env.obs_dim == 11 and env.state_bytes > 0


def test_foot_contact_reads_link_and_distance() -> None:
    contact = types.SimpleNamespace(
        link_idx=(jnp.array([-1, -1, -1, -1]), jnp.array([0, 3, 3, 6])),
        dist=jnp.array([-0.1, 0.2, -0.0, 0.05]),
    )
    # Foot 3 touches through its second contact (dist 0 counts); foot 6 is above the floor; link 5 has none.
    assert foot_contact(contact, (3, 6, 5)).tolist() == [True, False, False]


def test_backends() -> None:
    with pytest.raises(ValueError, match="almost never registers foot contact"):
        make_env("walker2d", backend="positional")
    assert make_env("walker2d", backend="positional", allow_contactless=True).backend == "positional"
    with pytest.raises(ValueError, match="not supported"):
        check_backend("mjx")
    with pytest.raises(ValueError, match="Brax v1"):
        check_backend("brax-v1")
    with pytest.raises(KeyError, match="known"):
        get_env_spec("walker3d")
    with pytest.raises(ValueError, match="episode_length"):
        make_env("walker2d", episode_length=0)


def _archive(obs_dim: int, action_dim: int, k: int, env: EnvInfo | None) -> Archive:
    spec = PolicySpec(obs_dim, action_dim, hidden_sizes=(4,))
    n = 3
    return Archive(
        params=np.zeros((n, spec.num_params), np.float32),
        measures=np.zeros((n, k), np.float32),
        objectives=np.zeros(n, np.float32),
        obs_mean=np.zeros((n, obs_dim), np.float32),
        obs_var=np.ones((n, obs_dim), np.float32),
        spec=spec,
        grid=GridSpec.unit((5,) * k),
        env=env,
        source="test.pdiff",
    )


def test_check_archive_fits() -> None:
    walker = get_env_spec("walker2d")
    check_archive_fits(_archive(17, 6, 2, EnvInfo("walker2d", "spring", 100)), walker)
    check_archive_fits(_archive(17, 6, 2, None), walker)
    with pytest.raises(ArchiveError, match=r"test\.pdiff.*observation size 18 != env's 17"):
        check_archive_fits(_archive(18, 6, 2, None), walker)
    with pytest.raises(ArchiveError, match="action size 3 != env's 6"):
        check_archive_fits(_archive(17, 3, 2, None), walker)
    with pytest.raises(ArchiveError, match="1 measures != env's 2 feet"):
        check_archive_fits(_archive(17, 6, 1, None), walker)
    with pytest.raises(ArchiveError, match="Brax v1.*cannot replay"):
        # Even with sizes that fit (walker2d's obs size is 17 on both), a Brax v1 archive is not replayable.
        check_archive_fits(_archive(17, 6, 2, EnvInfo("walker2d", "brax-v1", 1000)), walker)
    with pytest.raises(ArchiveError, match="made on env 'hopper'"):
        check_archive_fits(_archive(17, 6, 2, EnvInfo("hopper")), walker)
