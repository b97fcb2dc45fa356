"""The additive-coupling INN: exact inverse, unit Jacobian determinant, identity at initialisation."""

import pytest
import torch

from vla_adapter.heads.inn import AdditiveCouplingINN


def _randomized(inn: AdditiveCouplingINN) -> AdditiveCouplingINN:
    # Zero-init last layers make a fresh INN the identity; give it real shifts to test invertibility.
    with torch.no_grad():
        for net in inn.nets:
            net[-1].weight.normal_(std=0.5)
            net[-1].bias.normal_(std=0.5)
    return inn


@pytest.mark.parametrize("dim", [2, 3, 7, 56])
@pytest.mark.parametrize("cond_dim", [0, 6])
@pytest.mark.parametrize("partition", ["alternate", "permute"])
def test_round_trip(dim, cond_dim, partition):
    inn = _randomized(AdditiveCouplingINN(dim, num_blocks=4, hidden=32, cond_dim=cond_dim, partition=partition))
    x = torch.randn(16, dim)
    cond = torch.randn(16, cond_dim) if cond_dim else None
    y = inn(x, cond)
    assert (y - x).abs().max() > 1e-2  # the map is not the identity any more
    assert torch.allclose(inn.inverse(y, cond), x, atol=1e-5)
    assert torch.allclose(inn(inn.inverse(x, cond), cond), x, atol=1e-5)


@pytest.mark.parametrize("cond_dim", [0, 3])
def test_jacobian_determinant_is_one(cond_dim):
    inn = _randomized(AdditiveCouplingINN(5, num_blocks=3, hidden=16, cond_dim=cond_dim)).double()
    cond = torch.randn(1, cond_dim, dtype=torch.float64) if cond_dim else None
    x = torch.randn(5, dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda v: inn(v[None], cond)[0], x)  # (5, 5)
    assert not torch.allclose(jac, torch.eye(5, dtype=torch.float64))
    assert torch.linalg.det(jac).item() == pytest.approx(1.0, abs=1e-9)


def test_identity_at_initialisation():
    inn = AdditiveCouplingINN(9, cond_dim=4)
    x, cond = torch.randn(8, 9), torch.randn(8, 4)
    assert torch.equal(inn(x, cond), x)
    assert torch.equal(inn.inverse(x, cond), x)


def test_every_entry_is_shifted_by_some_block():
    for partition in ("alternate", "permute"):
        inn = AdditiveCouplingINN(7, num_blocks=4, partition=partition)
        shifted = torch.cat([inn._parts(i)[1] for i in range(4)]).unique()
        assert shifted.tolist() == list(range(7))


def test_bad_input():
    with pytest.raises(ValueError, match="dim >= 2"):
        AdditiveCouplingINN(1)
    with pytest.raises(ValueError, match="partition"):
        AdditiveCouplingINN(4, partition="random")
    inn = AdditiveCouplingINN(4, cond_dim=2)
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        inn(torch.randn(3, 5), torch.randn(3, 2))
    with pytest.raises(ValueError, match="cond"):
        inn(torch.randn(3, 4))
