"""ManiFlow's consistency flow: two points of one trajectory agree on its end, the draws, the step loop."""

import pytest
import torch
from test_heads import A, B, H, S, features, head

from vla_adapter.heads.flow import interpolate
from vla_adapter.heads.maniflow import consistency_target


def test_two_points_of_one_trajectory_agree_on_its_end():
    """From x_t, the target velocity over the rest of the path lands where the network's jump from the later
    point x_t' of the same straight path lands, whatever the network says (a random map here)."""
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(B, H, A, generator=g, dtype=torch.float64), torch.randn(B, H, A, generator=g).double()
    t = torch.tensor([0.0, 0.3, 0.5, 0.9], dtype=torch.float64)
    dt = torch.tensor([0.2, 0.5, 0.1, 0.05], dtype=torch.float64)
    w = torch.randn(A, A, generator=g, dtype=torch.float64)
    calls = []

    def jump(x, tt, d):
        calls.append((tt.clone(), d.clone()))
        return x @ w + tt[:, None, None] + d[:, None, None] ** 2

    x_t, target = consistency_target(jump, x0, x1, t, dt)
    w.requires_grad_()
    assert not consistency_target(jump, x0, x1, t, dt)[1].requires_grad  # the jump is a stop-gradient target
    w.requires_grad_(False)
    t2 = t + dt
    x_t2 = (1 - t2)[:, None, None] * x0 + t2[:, None, None] * x1  # the same pair's path, built here
    end_later = x_t2 + (1 - t2)[:, None, None] * jump(x_t2, t2, dt)
    assert torch.allclose(x_t, interpolate(x0, x1, t))
    assert torch.allclose(x_t + (1 - t)[:, None, None] * target, end_later)
    assert torch.allclose(calls[0][0], t2) and torch.equal(calls[0][1], dt)  # the network saw (t', dt)
    assert not torch.allclose(target, x1 - x0)  # not the flow-matching target


def test_at_the_end_of_the_path_the_target_is_the_flow_velocity():
    """t + dt >= 1 is clipped to 1, where x_t' is the data itself: the target is x1 - x0, the network unused."""
    x0, x1 = torch.randn(B, H, A), torch.randn(B, H, A)
    t, dt = torch.tensor([0.5, 0.7, 0.9, 0.0]), torch.tensor([0.6, 0.3, 0.5, 1.0])
    _, target = consistency_target(lambda x, tt, d: torch.full_like(x, 1e3), x0, x1, t, dt)
    assert torch.allclose(target, x1 - x0, atol=1e-4)


def test_the_draws_follow_maniflow():
    h = head("maniflow")
    torch.manual_seed(0)
    x0, time = h.draw_noise_and_time(4000)
    t, dt = time[:, 0], time[:, 1]
    ct = dt > 0
    assert x0.shape == (4000, H, A) and abs(ct.float().mean().item() - 0.25) < 0.03
    grid = t[ct] * 10
    assert torch.allclose(grid, grid.round(), atol=1e-5) and t[ct].max() <= 0.9 + 1e-6  # {0, .1, ..., .9}
    assert (dt[ct] <= 1).all() and (t[~ct] <= 0.999).all()
    assert t[~ct].mean() < 0.45  # s * Beta(1, 1.5) leans to the noise end (mean 0.4)


def test_the_loss_regresses_each_kind_of_sample_on_its_own_target():
    """dt = 0 rows: v(x_t, t, 0) against x1 - x0; dt > 0 rows: v(x_t, t, dt) against the consistency target
    (computed here from the head's own step velocity, which receives no gradient through the target)."""
    h = head("maniflow")
    with torch.no_grad():
        for p in h.parameters():
            p.normal_(std=0.2)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    noise = torch.randn(B, H, A)
    time = torch.tensor([[0.3, 0.0], [0.6, 0.0], [0.2, 0.4], [0.5, 0.3]])
    out = h.compute_loss(f, actions, state, noise=noise, time=time)
    ctx = h.encode(f, state)
    t, dt = time[:, 0], time[:, 1]
    x_t = interpolate(noise, actions, t)
    with torch.no_grad():
        t2 = t + dt
        x_t2 = interpolate(noise, actions, t2)
        end = x_t2 + (1 - t2)[:, None, None] * h.step_velocity(x_t2, t2, dt, ctx)
    target = torch.where(dt[:, None, None] > 0, (end - x_t) / (1 - t)[:, None, None], actions - noise)
    err = (h.step_velocity(x_t, t, dt, ctx) - target).pow(2)
    assert torch.allclose(out["loss"], err.mean(), atol=1e-5)
    assert torch.allclose(out["flow_loss"], err[:2].mean(), atol=1e-5)
    assert torch.allclose(out["consistency_loss"], err[2:].mean(), atol=1e-5)
    out["loss"].backward()
    assert all(p.grad is not None for p in h.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match=r"time \(4, 2\) = \(t, dt\)"):
        h.compute_loss(f, actions, state, noise=noise, time=t)
    with pytest.raises(ValueError, match="0 <= t < 1"):
        h.compute_loss(f, actions, state, noise=noise, time=torch.tensor([[1.0, 0.5]] * 4))


def test_n_steps_take_steps_of_one_over_n(monkeypatch):
    """With the exact step velocity of a single-point data set c (straight paths: (c - x) / (1 - t)), 1 and 3
    steps both land on c; the loop asks for (i/N, 1/N)."""
    h = head("maniflow")
    c = torch.randn(1, H, A, dtype=torch.float64)
    calls = []

    def exact(x, t, dt, ctx):
        calls.extend([t[0].item(), dt[0].item()])
        return (c - x) / (1 - t)[:, None, None]

    monkeypatch.setattr(h, "step_velocity", exact)
    x0 = torch.randn(B, H, A, dtype=torch.float64)
    for n in (1, 3):
        calls.clear()
        assert torch.allclose(h.integrate(x0, n, ctx={}), c.expand(B, H, A))
        assert calls == pytest.approx([x for i in range(n) for x in (i / n, 1 / n)])


def test_bad_configs():
    with pytest.raises(ValueError, match="consistency_fraction"):
        head("maniflow", consistency_fraction=1.5)
    with pytest.raises(ValueError, match="denoise_timesteps"):
        head("maniflow", denoise_timesteps=0)
    with pytest.raises(ValueError, match="no interval_fraction"):
        head("maniflow", interval_fraction=0.25)
    with pytest.raises(ValueError, match="continuous time"):
        head("maniflow", velocity={"width": 32, "num_blocks": 2, "num_time_buckets": 1000})
    h = head("maniflow", velocity_net="pi", velocity={"width": 32, "num_layers": 2})
    assert h.sample_actions(features(), torch.randn(B, S)).shape == (B, H, A)
