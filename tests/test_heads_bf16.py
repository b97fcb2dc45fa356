"""Every head under bf16 autocast (what ``mixed_precision="auto"`` picks on a bf16 GPU), run here on the CPU.

The INN and its sphere projection run in fp32 with autocast off, so the adapter's round trip stays exact.
"""

import pytest
import torch
from test_heads import A, B, H, S, features, head

from vla_adapter.heads import HEADS
from vla_adapter.heads.inn import AdditiveCouplingINN


def bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def _randomized(module):
    with torch.no_grad():  # zero-init last layers make an INN the identity: give it real shifts
        for net in module.nets:
            net[-1].weight.normal_(std=0.3)
            net[-1].bias.normal_(std=0.3)
    return module


@pytest.mark.parametrize("name", sorted(HEADS))
def test_each_head_trains_and_samples_under_bf16_autocast(name):
    h = head(name)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[1, -1] = False
    with bf16():
        out = h.compute_loss(f, actions, state, mask)
        out["loss"].backward()
    assert all(torch.isfinite(v) for v in out.values()), out
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in h.parameters() if p.requires_grad)
    h.eval()
    with bf16(), torch.no_grad():
        for steps in (1, 3):
            a = h.sample_actions(f, state, num_steps=steps)
            assert a.shape == (B, H, A) and torch.isfinite(a).all()


@pytest.mark.parametrize("cond_dim", [0, 5])
def test_inn_runs_in_fp32_under_autocast(cond_dim):
    inn = _randomized(AdditiveCouplingINN(12, num_blocks=4, hidden=16, cond_dim=cond_dim))
    x = torch.randn(8, 12)  # (B, dim)
    cond = torch.randn(8, cond_dim).bfloat16() if cond_dim else None  # what a Linear gives under autocast
    y_ref = inn(x, cond)
    with bf16():
        y = inn(x, cond)
        back = inn.inverse(y, cond)
    assert y.dtype == torch.float32 and torch.equal(y, y_ref)  # the same fp32 arithmetic as without autocast
    assert torch.allclose(back, x, atol=1e-5)
    assert inn(x.bfloat16(), cond).dtype == torch.bfloat16  # cast back to the input's dtype


@pytest.mark.parametrize("steps", [1, 3])
def test_flow_inn_sample_lies_on_the_sphere_under_autocast(steps):
    h = head("flow_inn", sphere_radius=2.0).eval()
    _randomized(h.inn)
    f, state = features(), torch.randn(B, S)
    with bf16(), torch.no_grad():
        got = h.sample_actions(f, state, num_steps=steps, noise=torch.randn(B, H, A))
        cond = h.encode(f, state)["adapter_cond"]
    assert got.dtype == torch.float32
    y = h.inn(got.reshape(B, -1), cond)  # (B, H*A): g of the action is on the sphere of radius 2
    assert torch.allclose(y.norm(dim=-1), torch.full((B,), 2.0), atol=1e-4)
