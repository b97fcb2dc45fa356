"""The shared flow-matching math and its time conventions."""

import pytest
import torch

from vla_adapter.heads.flow import (
    euler_integrate,
    interpolate,
    masked_mse,
    one_step_estimate,
    sample_time,
    velocity_target,
)


def test_interpolation_endpoints_and_target():
    x0, x1 = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    assert torch.allclose(interpolate(x0, x1, torch.zeros(3)), x0)  # noise at t = 0
    assert torch.allclose(interpolate(x0, x1, torch.ones(3)), x1)  # data at t = 1
    t = torch.rand(3)
    # along the straight path, the one-step estimate with the true velocity lands exactly on the data
    x_t = interpolate(x0, x1, t)
    assert torch.allclose(one_step_estimate(x_t, velocity_target(x0, x1), t), x1, atol=1e-6)


def test_euler_integrates_constant_velocity_exactly_and_counts_steps():
    x0, x1 = torch.randn(2, 3, 1), torch.randn(2, 3, 1)
    calls = []

    def v(x, t):
        calls.append(t[0].item())
        return x1 - x0

    for n in (1, 3, 10):
        calls.clear()
        assert torch.allclose(euler_integrate(v, x0, n), x1, atol=1e-5)
        assert calls == pytest.approx([i / n for i in range(n)])


def test_openpi_convention_converts_at_the_boundary():
    # openpi: x_t = t * noise + (1 - t) * actions, velocity noise - actions.
    noise, actions, t_pi = torch.randn(5, 2), torch.randn(5, 2), torch.rand(5)
    x_t_openpi = t_pi[:, None] * noise + (1 - t_pi[:, None]) * actions
    assert torch.allclose(interpolate(noise, actions, 1 - t_pi), x_t_openpi, atol=1e-6)  # our t = 1 - openpi's


def test_time_schedules_range_and_bias():
    torch.manual_seed(0)
    u = sample_time("uniform", 20000)
    pi = sample_time("openpi_beta", 20000)
    gr = sample_time("groot_beta", 20000)
    for t in (u, pi, gr):
        assert t.min() >= 0 and t.max() <= 1
    assert abs(u.mean() - 0.5) < 0.02
    # Beta(1.5, 1) has mean 0.6; both leans put more mass at the noisy end (t = 0 here).
    assert abs(pi.mean() - 0.999 * 0.4) < 0.02 and pi.max() <= 0.999
    assert abs(gr.mean() - (0.999 - 0.6) / 0.999) < 0.02
    assert (pi < 0.5).float().mean() > 0.6 and (gr < 0.5).float().mean() > 0.6


def test_masked_mse_ignores_masked_entries():
    pred, target = torch.zeros(2, 3), torch.ones(2, 3)
    target[1] = 100.0
    mask = torch.tensor([[1.0, 1, 1], [0, 0, 0]])
    assert masked_mse(pred, target, mask).item() == 1.0
