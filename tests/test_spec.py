"""The flat parameter layout is PPGA's, proven against a torch module built like PPGA's actor."""

import numpy as np
import pytest
import torch

from lightning_pdiff.archive import PolicySpec


class PPGAStyleActor(torch.nn.Module):
    """Built here independently of PolicySpec: PPGA declares actor_mean first, then actor_logstd."""

    def __init__(self, obs: int, act: int, hidden: int = 128) -> None:
        super().__init__()
        self.actor_mean = torch.nn.Sequential(
            torch.nn.Linear(obs, hidden),
            torch.nn.Tanh(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.Tanh(),
            torch.nn.Linear(hidden, act),
        )
        self.actor_logstd = torch.nn.Parameter(torch.randn(1, act))


@pytest.mark.parametrize(
    "obs,act,expected",
    [(17, 6, 19_596), (18, 6, 19_724), (87, 8, 28_816), (227, 17, 47_906)],
)
def test_num_params_match_ppga_lengths(obs, act, expected):
    assert PolicySpec(obs, act).num_params == expected


def test_flat_layout_equals_torch_cat_of_parameters():
    torch.manual_seed(0)
    actor = PPGAStyleActor(17, 6)
    flat = torch.cat([p.detach().flatten() for p in actor.parameters()])
    spec = PolicySpec(17, 6)
    named = spec.unflatten(flat)
    assert list(named) == [n for n, _ in actor.named_parameters()]  # same order, same names
    for name, p in actor.named_parameters():
        torch.testing.assert_close(named[name], p.detach(), rtol=0, atol=0)
    torch.testing.assert_close(spec.flatten(named), flat, rtol=0, atol=0)


def test_build_actor_and_batched_actions_agree_with_module():
    spec = PolicySpec(5, 3, (16, 8))
    torch.manual_seed(1)
    actors = [spec.build_actor() for _ in range(3)]
    flat = torch.stack([torch.cat([p.detach().flatten() for p in a.parameters()]) for a in actors])
    obs = torch.randn(3, 7, 5)
    got = spec.actions(flat, obs)
    want = torch.stack([a(obs[i]) for i, a in enumerate(actors)])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_infer_recovers_action_dim_and_rejects_bad_lengths():
    assert PolicySpec.infer(19_596, 17).action_dim == 6
    assert PolicySpec.infer(47_906, 227).action_dim == 17
    with pytest.raises(ValueError, match="does not fit"):
        PolicySpec.infer(19_597, 17)


def test_unflatten_rejects_wrong_length_and_dict_round_trip():
    spec = PolicySpec(4, 2, (8,), has_logstd=False)
    with pytest.raises(ValueError, match="needs"):
        spec.unflatten(torch.zeros(spec.num_params + 1))
    assert PolicySpec.from_dict(spec.to_dict()) == spec
    assert spec.num_params == 4 * 8 + 8 + 8 * 2 + 2
    assert np.prod(spec.tensor("actor_mean.2.weight").shape) == 16
