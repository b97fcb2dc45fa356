"""MeanFlow's defining property on an analytic flow, its target's gradient path, and its multi-step chaining."""

import pytest
import torch
from test_heads import A, B, H, S, features, head

from vla_adapter.heads.meanflow import meanflow_target

MU, SIGMA = 1.5, 0.5  # data ~ N(MU, SIGMA^2), noise ~ N(0, 1), x_t = (1 - t) x0 + t x1


def _gaussian_flow():
    """The marginal flow of the linear path between N(0, 1) and N(MU, SIGMA^2), in closed form: mean m_t = t MU,
    std s_t = sqrt((1 - t)^2 + t^2 SIGMA^2); the ODE maps x at t to m_r + (s_r / s_t)(x - m_t) at r."""

    def m(t):
        return t * MU

    def s(t):
        return ((1 - t) ** 2 + t**2 * SIGMA**2).sqrt()

    def velocity(x, t):  # d/dt of the map at r = t
        ds = (-(1 - t) + t * SIGMA**2) / s(t)
        return MU + ds / s(t) * (x - m(t))

    def mean_velocity(x, t, r):  # (x_r - x_t) / (r - t)
        return (m(r) + s(r) / s(t) * (x - m(t)) - x) / (r - t)

    return velocity, mean_velocity


def test_the_target_of_the_true_mean_velocity_is_itself():
    """u = v + (r - t) du/dt holds for the exact average velocity: the head's JVP target reproduces it, computed
    here in closed form; a target that drops the (r - t) du/dt term (plain flow matching) misses it."""
    velocity, mean_velocity = _gaussian_flow()
    g = torch.Generator().manual_seed(0)
    t = torch.rand(64, generator=g, dtype=torch.float64) * 0.8
    r = t + 0.05 + torch.rand(64, generator=g, dtype=torch.float64) * (0.95 - t)
    x = torch.randn(64, 1, generator=g, dtype=torch.float64)
    v = velocity(x, t[:, None])
    u, target = meanflow_target(lambda xx, tt: mean_velocity(xx, tt[:, None], r[:, None]), x, t, r, v)
    assert torch.allclose(u, mean_velocity(x, t[:, None], r[:, None]))
    assert torch.allclose(target, u, atol=1e-10)
    assert not torch.allclose(v, u, atol=1e-3)  # the interval term matters here
    # r = t: the target is the instantaneous velocity (flow matching)
    _, target = meanflow_target(lambda xx, tt: mean_velocity(xx, tt[:, None], tt[:, None] + 0.3), x, t, t, v)
    assert torch.allclose(target, v)


def test_the_target_is_detached_and_the_loss_trains_every_weight():
    h = head("meanflow")
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    noise, time = h.draw_noise_and_time(B)
    assert time.shape == (B, 2) and (time[:, 0] <= time[:, 1]).all()
    out = h.compute_loss(f, actions, state, noise=noise, time=time)
    out["loss"].backward()
    assert all(p.grad is not None for p in h.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match=r"time \(4, 2\) = \(t, r\)"):
        h.compute_loss(f, actions, state, noise=noise, time=time[:, 0])


def test_n_steps_chain_the_mean_velocity_over_equal_intervals(monkeypatch):
    """With the exact average velocity, 1 step and 3 steps both land on the flow's end point; the head's loop
    calls u on [i/N, (i+1)/N]."""
    _, mean_velocity = _gaussian_flow()
    h = head("meanflow")
    calls = []

    def exact(x, t, r, ctx):
        calls.extend([t[0].item(), r[0].item()])
        return mean_velocity(x, t[:, None, None], r[:, None, None])

    monkeypatch.setattr(h, "_u", exact)
    x0 = torch.randn(B, H, A, dtype=torch.float64)
    want = MU + SIGMA * x0  # the map from t = 0 to t = 1
    for n in (1, 3):
        calls.clear()
        assert torch.allclose(h.integrate(x0, n, ctx={}), want)
        assert calls == pytest.approx([x for i in range(n) for x in (i / n, (i + 1) / n)])


def test_bad_configs():
    with pytest.raises(ValueError, match="continuous time"):
        head("meanflow", velocity={"width": 32, "num_blocks": 2, "num_time_buckets": 1000})
    with pytest.raises(ValueError, match="adanorm"):
        head("meanflow", velocity_net="pi", velocity={"width": 32, "num_layers": 2, "time_conditioning": "mlp"})
    with pytest.raises(ValueError, match="interval_fraction"):
        head("meanflow", interval_fraction=1.5)
    h = head("meanflow", velocity_net="pi", velocity={"width": 32, "num_layers": 2})
    assert h.sample_actions(features(), torch.randn(B, S)).shape == (B, H, A)
