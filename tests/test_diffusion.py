"""The DDPM/DDIM head: its schedule, its loss against an independently built x_k, and DDIM (eta = 0) on a
known Gaussian, where the exact noise prediction is available in closed form."""

import pytest
import torch
from test_heads import A, B, H, S, features, head

from vla_adapter.heads.diffusion import ddim_timesteps, squared_cosine_alphas_cumprod

MU, SIGMA = 1.5, 0.5  # data ~ N(MU, SIGMA^2) in every entry


def test_schedule_and_trailing_steps():
    abar = squared_cosine_alphas_cumprod(100)
    assert abar.shape == (100,) and (abar[1:] < abar[:-1]).all()
    assert abar[0] > 0.999 and abar[-1] < 1e-6
    assert ddim_timesteps(100, 10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert ddim_timesteps(100, 1) == [99] and ddim_timesteps(100, 100) == list(range(99, -1, -1))
    with pytest.raises(ValueError, match="num_steps"):
        ddim_timesteps(100, 0)


@pytest.mark.parametrize("prediction", ["sample", "epsilon"])
def test_loss_is_the_prediction_error_at_the_forward_sample(prediction):
    h = head("diffusion", prediction=prediction)
    f, state, x1 = features(), torch.randn(B, S), torch.randn(B, H, A)
    eps, k = torch.randn(B, H, A), torch.tensor([0.0, 10.0, 50.0, 99.0])
    abar = squared_cosine_alphas_cumprod(100).float()[k.long()].view(-1, 1, 1)
    x_k = abar.sqrt() * x1 + (1 - abar).sqrt() * eps
    target = x1 if prediction == "sample" else eps
    want = (h.net(x_k, 1 - k / 100, h.net.encode(f, state)) - target).pow(2).mean()
    got = h.compute_loss(f, x1, state, noise=eps, time=k)["loss"]
    assert torch.allclose(got, want, atol=1e-6)


def _exact(prediction):
    """E[eps | x_k = x] = sqrt(1 - abar) (x - sqrt(abar) MU) / (abar SIGMA^2 + 1 - abar) for data N(MU, SIGMA^2),
    or E[x1 | x_k = x] = MU + sqrt(abar) SIGMA^2 (x - sqrt(abar) MU) / (abar SIGMA^2 + 1 - abar)."""

    def predict(x, k, ctx):
        abar = squared_cosine_alphas_cumprod(100)[k.long()].to(x.dtype).view(-1, 1, 1)
        residual = (x - abar.sqrt() * MU) / (abar * SIGMA**2 + 1 - abar)
        return (1 - abar).sqrt() * residual if prediction == "epsilon" else MU + abar.sqrt() * SIGMA**2 * residual

    return predict


@pytest.mark.parametrize("prediction", ["sample", "epsilon"])
def test_ddim_with_the_exact_prediction_maps_noise_onto_the_data(prediction, monkeypatch):
    """DDIM with eta = 0 is deterministic and, with the exact prediction (of the noise or of x1), carries
    N(0, 1) onto the data's Gaussian along the probability-flow map z -> MU + SIGMA z, to a first-order
    discretization error (measured with eps: max 0.26 at 10 steps, 0.028 at 100); one step from pure noise
    lands on the mean (the spread is lost)."""
    h = head("diffusion", clip_sample=0.0, prediction=prediction).double()
    monkeypatch.setattr(h, "_predict", _exact(prediction))
    z = torch.randn(256, H, A, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    f = features(256)
    f, state = type(f)(f.hidden.double(), f.mask), torch.randn(256, S, dtype=torch.float64)
    err = {}
    for steps in (1, 10, 100):
        out = h.sample_actions(f, state, num_steps=steps, noise=z)
        assert torch.equal(out, h.sample_actions(f, state, num_steps=steps, noise=z))
        err[steps] = (out - (MU + SIGMA * z)).abs().max().item()
        if steps == 1:
            assert (out - MU).abs().max() < 0.01
    assert err[100] < 0.04 and err[10] < 0.3 and err[100] < err[10] / 5, err
