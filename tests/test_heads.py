"""Every head through the public interface: shapes, masks, determinism, step counts, learning, bad input."""

import json

import pytest
import torch

from vla_adapter.heads import HEADS, BackboneFeatures, make_head
from vla_adapter.heads.flow import one_step_estimate
from vla_adapter.heads.layers import tap_of_layer

B, K, L, D, H, A, S = 4, 3, 6, 32, 4, 3, 2
SMALL = {
    "pi": {"width": 32, "num_layers": 3},
    "groot": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2},
    "flow_inn": {
        "velocity": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2},
        "inn_hidden": 32,
        "adapter_cond_dim": 16,
    },
    "l1": {"network_options": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2}},
    "maniflow": {"velocity": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2}},
    "meanflow": {"velocity": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2}},
    "diffusion": {"network_options": {"width": 32, "num_blocks": 4, "num_context_layers": 1, "num_future_tokens": 2}},
}
DEFAULT_STEPS = {"pi": 10, "groot": 4, "flow_inn": 1, "l1": 1, "maniflow": 1, "meanflow": 1, "diffusion": 10}


def head(name, **extra):
    return make_head(name, action_dim=A, horizon=H, feature_dim=D, state_dim=S, **{**SMALL[name], **extra})


def features(b=B, length=L):
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[0, -2:] = False  # one sample with padding
    return BackboneFeatures(torch.randn(b, K, length, D), mask)


def test_registry_and_defaults():
    assert set(HEADS) == {"pi", "groot", "flow_inn", "l1", "maniflow", "meanflow", "diffusion"}
    for name, steps in DEFAULT_STEPS.items():
        assert make_head(name, action_dim=A, horizon=H, feature_dim=D).config.num_steps == steps
    assert make_head("pi", action_dim=A, horizon=H, feature_dim=D).config.time_schedule == "openpi_beta"
    assert make_head("groot", action_dim=A, horizon=H, feature_dim=D).config.time_schedule == "groot_beta"
    assert make_head("flow_inn", action_dim=A, horizon=H, feature_dim=D).config.time_schedule == "uniform"


@pytest.mark.parametrize("name", sorted(HEADS))
def test_shapes_and_loss_parts(name):
    h = head(name)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    out = h.compute_loss(f, actions, state)
    assert out["loss"].dim() == 0 and torch.isfinite(out["loss"])
    assert {"l1": "l1_loss", "diffusion": "diffusion_loss"}.get(name, "flow_loss") in out
    if name == "flow_inn":
        assert {"recon_loss", "latent_loss"} <= set(out)
    out["loss"].backward()
    assert all(p.grad is not None for p in h.parameters() if p.requires_grad)
    assert h.sample_actions(f, state).shape == (B, H, A)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_padding_is_masked_out(name):
    h = head(name)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[1, -2:] = False
    changed = actions.clone()
    changed[1, -2:] = 1e3  # padded steps hold garbage
    torch.manual_seed(1)
    ref = h.compute_loss(f, actions, state, mask)["loss"]
    torch.manual_seed(1)
    got = h.compute_loss(f, changed, state, mask)["loss"]
    assert torch.allclose(ref, got)
    torch.manual_seed(1)
    assert not torch.allclose(h.compute_loss(f, changed, state)["loss"], ref)
    # (B, H, A) masks work too: masking one dim everywhere (flow_inn takes per-step masks only, see below)
    dim_mask = torch.ones(B, H, A, dtype=torch.bool)
    dim_mask[..., -1] = False
    changed = actions.clone()
    changed[..., -1] = 1e3
    if name == "flow_inn":
        with pytest.raises(ValueError, match="per-step action mask"):
            h.compute_loss(f, actions, state, dim_mask)
        return
    torch.manual_seed(1)
    a = h.compute_loss(f, actions, state, dim_mask)["loss"]
    torch.manual_seed(1)
    assert torch.allclose(a, h.compute_loss(f, changed, state, dim_mask)["loss"])


@pytest.mark.parametrize("name", sorted(set(HEADS) - {"l1"}))
def test_sampling_is_deterministic_given_noise(name):
    h = head(name).eval()
    f, state, noise = features(), torch.randn(B, S), torch.randn(B, H, A)
    a1 = h.sample_actions(f, state, num_steps=3, noise=noise)
    torch.manual_seed(123)
    a2 = h.sample_actions(f, state, num_steps=3, noise=noise)
    assert torch.equal(a1, a2)
    assert not torch.allclose(a1, h.sample_actions(f, state, num_steps=3, noise=torch.randn(B, H, A)))


def test_l1_is_a_noise_free_regression_with_an_l1_loss():
    """l1 ignores noise and step count, and its loss is the mean absolute error over the real entries, computed
    here from its own prediction."""
    h = head("l1").eval()
    f, state, actions = features(), torch.randn(B, S), torch.randn(B, H, A)
    pred = h.sample_actions(f, state)
    assert torch.equal(pred, h.sample_actions(f, state, num_steps=5, noise=torch.randn(B, H, A)))
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[0, -3:] = False
    want = (pred - actions).abs()[mask].mean()
    got = h.compute_loss(f, actions, state, mask, noise=torch.randn(B, H, A), time=torch.rand(B))["loss"]
    assert torch.allclose(got, want, atol=1e-6)
    assert not torch.allclose(got, (pred - actions).pow(2)[mask].mean())  # L1, not MSE


@pytest.mark.parametrize("num_layers", [1, 2, 3, 4, 5, 6, 7, 12])
@pytest.mark.parametrize("num_taps", [1, 2, 3, 4])
def test_tap_of_layer_reads_the_deepest_tap(num_layers, num_taps):
    taps = [tap_of_layer(i, num_layers, num_taps) for i in range(num_layers)]
    assert taps[-1] == num_taps - 1 and (num_layers == 1 or taps[0] == 0)
    assert taps == sorted(taps)  # shallow to deep
    if num_layers >= num_taps:  # every tap read, by groups of consecutive layers as equal as they can be
        sizes = [taps.count(k) for k in range(num_taps)]
        assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1
    else:  # each layer a different tap
        assert len(set(taps)) == num_layers


@pytest.mark.parametrize(
    "name,options,read",
    [
        ("pi", {"num_layers": 1}, [2]),
        ("pi", {"num_layers": 2}, [0, 2]),
        ("pi", {"num_layers": 3}, [0, 1, 2]),
        ("groot", {"num_blocks": 2}, [2]),  # one cross-attention block
        ("groot", {"num_blocks": 4}, [0, 2]),  # two: the shallowest and the deepest tap
        ("groot", {"num_blocks": 6}, [0, 1, 2]),
        ("flow_inn", {}, [0, 2]),  # its velocity DiT has two cross-attention blocks
        ("flow_inn", {"velocity_net": "pi", "velocity": {"width": 32, "num_layers": 2}}, [0, 2]),
    ],
)
def test_velocity_reads_the_taps_it_maps(name, options, read):
    """The velocity changes when a read tap's features change, and not when an unread tap's do."""
    h = head(name, **options).eval()
    f, state, x, t = features(), torch.randn(B, S), torch.randn(B, H, A), torch.rand(B)
    with torch.no_grad():
        ref = h.velocity(x, t, h.encode(f, state))
        for k in range(K):
            hidden = f.hidden.clone()
            hidden[:, k] += torch.randn(B, L, D)
            got = h.velocity(x, t, h.encode(BackboneFeatures(hidden, f.mask), state))
            assert torch.allclose(got, ref) == (k not in read), f"tap {k}"


def _count_calls(modules):
    counter = {"n": 0}

    def hook(*_):
        counter["n"] += 1

    handles = [m.register_forward_hook(hook) for m in modules]
    return counter, handles


@pytest.mark.parametrize("name", sorted(HEADS))
def test_default_steps_and_context_computed_once(name):
    h = head(name).eval()
    f, state = features(), torch.randn(B, S)
    steps, h1 = _count_calls([h.net])
    ctx_proj = [m.ctx_kv for m in h.net.modules() if getattr(m, "ctx_kv", None) is not None]
    assert ctx_proj
    kv, h2 = _count_calls(ctx_proj)
    h.sample_actions(f, state)
    assert steps["n"] == DEFAULT_STEPS[name]
    assert kv["n"] == len(ctx_proj)  # each projection once per call
    steps["n"] = kv["n"] = 0
    h.sample_actions(f, state, num_steps=7)
    assert steps["n"] == (1 if name == "l1" else 7) and kv["n"] == len(ctx_proj)  # l1: one pass, whatever asked
    for handle in h1 + h2:
        handle.remove()


def test_flow_inn_multistep_is_euler_then_adapter():
    h = head("flow_inn").eval()
    with torch.no_grad():
        for net in h.inn.nets:  # a non-trivial adapter
            net[-1].weight.normal_(std=0.3)
    f, state, noise = features(), torch.randn(B, S), torch.randn(B, H, A)
    n = 4
    got = h.sample_actions(f, state, num_steps=n, noise=noise)
    ctx = h.encode(f, state)
    x = noise  # Euler to t = (n-1)/n in n-1 steps of 1/n, then the one-step estimate and the adapter
    for i in range(n - 1):
        t = torch.full((B,), i / n)
        x = x + h.velocity(x, t, ctx) / n
    t = torch.full((B,), (n - 1) / n)
    x_hat = one_step_estimate(x, h.velocity(x, t, ctx), t)
    expected = h.adapt(x_hat, ctx["adapter_cond"])[0]
    assert torch.allclose(got, expected, atol=1e-5)
    # the adapter output lies on g⁻¹ of the sphere
    y = h.inn(got.reshape(B, -1), ctx["adapter_cond"])
    assert torch.allclose(y.norm(dim=-1), torch.ones(B), atol=1e-4)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_every_head_reads_the_state(name):
    """With random weights (zero-init output layers would hide everything), the sampled chunk and the loss's
    gradient depend on the state: fails if a head drops its state token (the only state path by default)."""
    h = head(name).eval()
    with torch.no_grad():
        for p in h.parameters():
            p.normal_(std=0.3)
    f, noise = features(), torch.randn(B, H, A)
    s1, s2 = torch.randn(B, S), torch.randn(B, S)
    a1, a2 = h.sample_actions(f, s1, num_steps=2, noise=noise), h.sample_actions(f, s2, num_steps=2, noise=noise)
    assert (a1 - a2).abs().amax(dim=(1, 2)).min() > 1e-4  # every sample's chunk moves with its state
    state = s1.clone().requires_grad_()
    _, t = h.draw_noise_and_time(B)  # (B,), or (B, 2): (t, r) for meanflow, (t, dt) for maniflow
    h.compute_loss(f, torch.randn(B, H, A), state, noise=noise, time=t)["loss"].backward()
    assert state.grad.abs().sum(dim=1).min() > 0


def test_flow_inn_padded_estimate_entries_cannot_move_the_real_ones():
    """The padded entries of x̂ are replaced by the (zeroed) target before the adapter: whatever the velocity
    says there, the reconstruction and latent terms of the chunk are unchanged (fails without that guard)."""
    h = head("flow_inn", sphere_radius=2.0)
    with torch.no_grad():
        for net in h.inn.nets:  # a non-trivial adapter mixes every entry of a chunk
            net[-1].weight.normal_(std=0.3)
    f, state = features(), torch.randn(B, S)
    mask = torch.ones(B, H, A)
    mask[:, -1] = 0  # the last step of every chunk is padding
    x1, x_t, v, t = torch.randn(B, H, A) * mask, torch.randn(B, H, A), torch.randn(B, H, A), torch.rand(B)
    garbage = v.clone()
    garbage[:, -1] = 1e3
    ctx = h.encode(f, state)
    zero = torch.tensor(0.0)
    ref = h.loss_terms(zero, x_t=x_t, t=t, v=v, x1=x1, mask=mask, ctx=ctx)
    got = h.loss_terms(zero, x_t=x_t, t=t, v=garbage, x1=x1, mask=mask, ctx=ctx)
    assert ref["recon_loss"] > 1e-3 and torch.equal(ref["recon_loss"], got["recon_loss"])


@pytest.mark.parametrize("steps", [1, 3])
def test_flow_inn_samples_map_onto_its_sphere(steps):
    """Independent of how the head composes them: g(sampled chunk) has norm r for every sample. Fails if the
    adapter or the sphere projection is skipped at inference."""
    h = head("flow_inn", sphere_radius=2.5).eval()
    with torch.no_grad():
        for p in h.parameters():
            p.normal_(std=0.3)
    f, state = features(), torch.randn(B, S)
    chunk = h.sample_actions(f, state, num_steps=steps, noise=torch.randn(B, H, A))
    cond = h.adapter_cond(f.pooled(-1))
    assert torch.allclose(h.inn(chunk.reshape(B, -1), cond).norm(dim=-1), torch.full((B,), 2.5), atol=1e-4)


def test_flow_inn_takes_per_step_masks_only():
    """One padded entry used to drop its chunk from the latent term silently (latent 0); now it is refused."""
    h = head("flow_inn")
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    entry = torch.ones(B, H, A, dtype=torch.bool)
    entry[2, 1, 0] = False
    with pytest.raises(ValueError, match=r"per-step action mask \(\(B, H\)"):
        h.compute_loss(f, actions, state, entry)
    step = torch.ones(B, H, dtype=torch.bool)
    step[2, 1] = False
    noise, t = torch.randn(B, H, A), torch.rand(B)
    by_step = h.compute_loss(f, actions, state, step, noise=noise, time=t)
    for per_step in (step[..., None], step[..., None].expand(B, H, A)):  # the same mask as (B, H, 1|A)
        got = h.compute_loss(f, actions, state, per_step, noise=noise, time=t)
        assert all(torch.equal(got[k], by_step[k]) for k in by_step)


def test_flow_inn_latent_term_is_over_unpadded_chunks():
    """Known answer: with chunk 1 padded, every term of the other chunks is what they give alone, unmasked."""
    h = head("flow_inn")
    with torch.no_grad():
        for net in h.inn.nets:  # a non-trivial adapter
            net[-1].weight.normal_(std=0.3)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    noise, t = torch.randn(B, H, A), torch.rand(B)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[1, -1] = False
    got = h.compute_loss(f, actions, state, mask, noise=noise, time=t)
    keep = torch.tensor([0, 2, 3])
    alone = h.compute_loss(
        BackboneFeatures(f.hidden[keep], f.mask[keep]), actions[keep], state[keep], noise=noise[keep], time=t[keep]
    )
    assert got["latent_loss"] > 1e-3
    assert torch.allclose(got["latent_loss"], alone["latent_loss"], rtol=1e-5)
    all_padded = mask.clone()
    all_padded[:, -1] = False
    assert h.compute_loss(f, actions, state, all_padded, noise=noise, time=t)["latent_loss"] == 0


def test_flow_inn_loss_is_the_papers_formula():
    """Known answer (issue 11): the loss composed here from the head's own parts, step by step as the paper writes
    it, equals compute_loss term by term. Fails if the latent term is dropped, the reconstruction is taken on x̂
    instead of x_pre, or the (1 - t) factor of x̂ = x_t + (1 - t) v is lost."""
    h = head("flow_inn", alpha=0.7)
    with torch.no_grad():
        for net in h.inn.nets:  # a non-trivial adapter (identity at init)
            net[-1].weight.normal_(std=0.3)
    f, x1, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    x0, t = torch.randn(B, H, A), torch.rand(B)
    got = h.compute_loss(f, x1, state, noise=x0, time=t)
    with torch.no_grad():
        ctx = h.encode(f, state)
        tt = t.view(B, 1, 1)
        x_t = (1 - tt) * x0 + tt * x1  # noise at t = 0, data at t = 1
        v = h.net(x_t, t, ctx)
        flow = ((v - (x1 - x0)) ** 2).mean()
        x_hat = x_t + (1 - tt) * v
        cond = ctx["adapter_cond"]
        y = h.inn(x_hat.reshape(B, -1), cond)
        y_tilde = y / y.norm(dim=-1, keepdim=True)  # r = 1
        x_pre = h.inn.inverse(y_tilde, cond).view(B, H, A)
        recon = ((x_pre - x1) ** 2).mean()
        latent = ((y_tilde - h.inn(x1.reshape(B, -1), cond)) ** 2).mean()
    for name, want in [("flow_loss", flow), ("recon_loss", recon), ("latent_loss", latent)]:
        assert torch.allclose(got[name], want, rtol=1e-5, atol=1e-7), name
    assert torch.allclose(got["loss"], recon + latent + 0.7 * flow, rtol=1e-5)
    assert latent > 1e-3 and (x_pre - x_hat).abs().max() > 1e-3  # the adapter and its terms matter here


def test_pi_state_token_does_not_see_the_actions_and_masked_tokens_are_unread():
    """Issue 11: pi's block-causal suffix (the state token never attends to the action tokens) and every head's
    backbone padding mask (a masked token's value cannot change the output)."""
    h = head("pi")
    net = h.net
    f, state = features(), torch.randn(B, S)
    with torch.no_grad():
        ctx = net.encode(f, state)
        seen = {}
        hook = net.layers[-1].register_forward_hook(lambda m, i, o: seen.__setitem__("tokens", o))
        x, t = torch.randn(B, H, A), torch.rand(B)
        net(x, t, ctx)
        first = seen["tokens"][:, 0].clone()  # the state token after the last layer
        net(x + torch.randn(B, H, A), t, ctx)
        hook.remove()
    assert torch.allclose(first, seen["tokens"][:, 0], atol=1e-6)  # actions changed, state token did not
    for name in ("pi", "groot", "flow_inn"):
        hh = head(name).eval()
        f = features()
        noise = torch.randn(B, H, A)
        other = BackboneFeatures(f.hidden.clone(), f.mask)
        other.hidden[0, :, -2:] = 100.0  # sample 0's masked tokens (features() masks its last two)
        with torch.no_grad():
            a = hh.sample_actions(f, state, noise=noise)
            b = hh.sample_actions(other, state, noise=noise)
        assert torch.allclose(a, b, atol=1e-5), name


@pytest.mark.parametrize(
    "name,options",
    [
        ("pi", {"time_conditioning": "adanorm"}),
        ("flow_inn", {"velocity_net": "pi", "velocity": {"width": 32, "num_layers": 3}}),
        ("flow_inn", {"zero_noise": True, "time_embedding": False}),
        ("flow_inn", {"condition_adapter": False, "inn_partition": "permute", "alpha": 0.5}),
    ],
)
def test_options(name, options):
    h = head(name, **options)
    f, actions, state = features(), torch.randn(B, H, A), torch.randn(B, S)
    assert torch.isfinite(h.compute_loss(f, actions, state)["loss"])
    h.eval()
    a = h.sample_actions(f, state)
    assert a.shape == (B, H, A)
    if options.get("zero_noise"):  # x0 = 0: sampling needs no noise to be deterministic
        assert torch.equal(a, h.sample_actions(f, state))
    if options.get("time_embedding") is False:
        ctx, x = h.encode(f, state), torch.randn(B, H, A)
        assert torch.equal(h.velocity(x, torch.zeros(B), ctx), h.velocity(x, torch.full((B,), 0.7), ctx))


def test_bad_input():
    with pytest.raises(ValueError, match=r"unknown head 'flow-inn' \(did you mean 'flow_inn'\?\).*meanflow, pi"):
        make_head("flow-inn", action_dim=A, horizon=H, feature_dim=D)
    with pytest.raises(ValueError, match="unknown option.*'widht'"):
        make_head("pi", action_dim=A, horizon=H, feature_dim=D, widht=3)
    with pytest.raises(ValueError, match="time_conditioning.*'film'"):
        make_head("pi", action_dim=A, horizon=H, feature_dim=D, time_conditioning="film")
    with pytest.raises(ValueError, match="action_dim must be > 0"):
        make_head("groot", action_dim=0, horizon=H, feature_dim=D)
    with pytest.raises(ValueError, match="unknown velocity option.*'depth'"):
        make_head("flow_inn", action_dim=A, horizon=H, feature_dim=D, velocity={"depth": 2})
    with pytest.raises(ValueError, match="num_heads"):
        make_head("groot", action_dim=A, horizon=H, feature_dim=D, width=30, num_heads=4)
    with pytest.raises(ValueError, match="tap_of_layer needs.*layer=3, num_layers=3"):
        tap_of_layer(3, 3, K)
    h = head("pi")
    f = features()
    with pytest.raises(ValueError, match=r"actions must be \(B, H, A\) = \(4, 4, 3\), got \(4, 4, 5\)"):
        h.compute_loss(f, torch.randn(B, H, 5), torch.randn(B, S))
    with pytest.raises(ValueError, match="state_dim=2 but got no state"):
        h.compute_loss(f, torch.randn(B, H, A))
    with pytest.raises(ValueError, match=r"state must be \(B, S\)"):
        h.sample_actions(f, torch.randn(B, S + 1))
    bad = torch.randn(B, H, A)
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        h.compute_loss(f, bad, torch.randn(B, S))
    with pytest.raises(ValueError, match="NaN"):
        h.compute_loss(f, torch.randn(B, H, A), torch.tensor([[float("inf"), 0.0]] * B))
    with pytest.raises(ValueError, match="features"):
        h.compute_loss(
            BackboneFeatures(torch.randn(B, 2, L, D), torch.ones(B, L)), torch.randn(B, H, A), torch.randn(B, S)
        )


# --------------------------------------------------------------------------- learning
NUM_CLASSES = 8


def _problem():
    g = torch.Generator().manual_seed(0)
    emb = torch.randn(NUM_CLASSES, K, L, D, generator=g)  # one "observation" per class
    targets = torch.rand(NUM_CLASSES, H, A, generator=g) * 2 - 1  # the chunk each class asks for
    states = torch.randn(NUM_CLASSES, S, generator=g)
    return emb, targets, states


def _fixed_loss(h, emb, targets, states) -> float:
    """The loss on every class x 8 draws of (t, noise) fixed by a seed: comparable before and after."""
    with torch.random.fork_rng():
        torch.manual_seed(7)
        c = torch.arange(NUM_CLASSES).repeat(8)
        with torch.no_grad():
            f = BackboneFeatures(emb[c], torch.ones(len(c), L, dtype=torch.bool))
            return h.compute_loss(f, targets[c], states[c])["loss"].item()


@pytest.mark.slow  # 30-130 s a head on this machine: make test-slow (and CI) runs it, make test does not
@pytest.mark.parametrize("name", sorted(HEADS))
def test_each_head_learns_a_conditional_problem(name):
    emb, targets, states = _problem()
    h = head(name)
    opt = torch.optim.AdamW(h.parameters(), lr=3e-3)
    mask = torch.ones(16, L, dtype=torch.bool)
    before = _fixed_loss(h, emb, targets, states)
    for _ in range(400):
        c = torch.randint(0, NUM_CLASSES, (16,))
        f = BackboneFeatures(emb[c] + 0.05 * torch.randn(16, K, L, D), mask)
        loss = h.compute_loss(f, targets[c], states[c])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = _fixed_loss(h, emb, targets, states)
    h.eval()
    with torch.no_grad():
        pred = h.sample_actions(BackboneFeatures(emb, torch.ones(NUM_CLASSES, L, dtype=torch.bool)), states)
    err, var = (pred - targets).pow(2).mean().item(), targets.var().item()
    print(
        f"{name}: loss {before:.3f} -> {after:.4f}; sampled MSE {err:.4f} at {DEFAULT_STEPS[name]} steps "
        f"(var {var:.3f})"
    )
    assert after < before / 10, f"{name}: loss {before:.3f} -> {after:.4f}"
    assert err < 0.1 * var


def _train_on_states(net, target, feats, s_dim: int, steps: int, batch: int) -> None:
    """AdamW at lr 1e-3 on random states s ~ N(0, I) (B, s_dim) with actions target(s) and noise features; then
    eval mode."""
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    for _ in range(steps):
        s = torch.randn(batch, s_dim)
        loss = net.compute_loss(feats(batch), target(s), state=s)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()


def _state_problem_ratio(name: str, options: dict, steps: int = 1500) -> float:
    """Trains a head on actions that are a smooth function of a 22-d state (as the privileged-state LIBERO data
    are; the backbone features are noise) and returns its sampled MSE / target variance on new states."""
    torch.set_num_threads(1)
    s_dim, h, a = 22, 8, 7
    w = torch.randn(s_dim, h * a, generator=torch.Generator().manual_seed(1)) / s_dim**0.5

    def target(s):
        return torch.tanh(2 * s @ w).view(-1, h, a)  # (B, H, A)

    def feats(b):
        return BackboneFeatures(torch.randn(b, 3, 6, 32), torch.ones(b, 6, dtype=torch.bool))

    torch.manual_seed(0)
    net = make_head(name, action_dim=a, horizon=h, feature_dim=32, state_dim=s_dim, **options)
    _train_on_states(net, target, feats, s_dim, steps, batch=32)
    s = torch.randn(256, s_dim)
    with torch.no_grad():
        pred = net.sample_actions(feats(256), state=s)
    return ((pred - target(s)) ** 2).mean().item() / target(s).var().item()


def _small_cpu_options(name: str) -> dict:
    """The embedded CPU default's head options (recipes.CPU_HEAD_OPTIONS), at half width and depth."""
    from vla_adapter.recipes import CPU_HEAD_OPTIONS

    opts = json.loads(json.dumps(CPU_HEAD_OPTIONS[name]))
    net = opts["velocity"] if name == "flow_inn" else opts
    net.update(width=64, **({"num_layers": 2} if name == "pi" else {"num_blocks": 2}))
    if name == "flow_inn":
        opts["inn_hidden"] = 64
    return opts


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pi", "groot", "flow_inn"])
def test_the_cpu_default_heads_learn_a_function_of_the_state_fast(name):
    """Every head as the embedded default configures it picks up its state conditioning in 1500 small steps.
    Measured (sampled MSE / variance): pi 0.25, groot 0.25 (their default steps), flow_inn 0.37 (one step); the
    settings the defaults replaced were far slower: pi with pi0's time-into-tokens MLP 1.26, groot with the state
    as a token only 0.43."""
    ratio = _state_problem_ratio(name, _small_cpu_options(name))
    print(f"{name}: sampled MSE / variance {ratio:.3f}")
    assert ratio < 0.4


@pytest.mark.slow  # ~22 s on this machine
def test_the_adapter_puts_one_step_chunks_closer_to_a_fixed_norm_target():
    """A learning problem on which the adapter measurably matters: two-entry chunks of a fixed norm sqrt(H*A)
    whose direction is a smooth function of the state (the data lie on a circle), flow_inn with its sphere at that
    radius. After training, the same head's one-step chunk with its adapter (x_pre) is much closer to the target
    than its own raw one-step estimate x_hat (no adapter at inference, no sphere projection): measured over seeds
    0-2, MSE / variance 0.035-0.048 against 0.064-0.082. At the default r = 1 the adapter hurts here instead
    (0.107-0.127 against 0.059-0.076: a volume-preserving INN cannot map a circle of radius sqrt(2) onto the unit
    circle), which is why r = sqrt(H*A) is the setting to warm-start from."""
    torch.set_num_threads(1)
    h, a, s_dim = 2, 1, 6
    radius = (h * a) ** 0.5
    w = torch.randn(s_dim, h * a, generator=torch.Generator().manual_seed(1))

    def target(s):
        y = torch.sin(1.5 * s @ w / s_dim**0.5) + 0.1
        return (radius * y / y.norm(dim=-1, keepdim=True)).view(-1, h, a)  # (B, H, A) on the circle

    def feats(b, g=None):
        return BackboneFeatures(torch.randn(b, 3, 6, 32, generator=g), torch.ones(b, 6, dtype=torch.bool))

    torch.manual_seed(0)
    net = make_head("flow_inn", action_dim=a, horizon=h, feature_dim=32, state_dim=s_dim,
                    **{**_small_cpu_options("flow_inn"), "sphere_radius": radius})  # fmt: skip
    _train_on_states(net, target, feats, s_dim, 600, batch=64)
    g = torch.Generator().manual_seed(123)
    f, s, x0 = feats(512, g), torch.randn(512, s_dim, generator=g), torch.randn(512, h, a, generator=g)
    with torch.no_grad():
        adapted = net.sample_actions(f, state=s, num_steps=1, noise=x0)  # (B, H, A)
        raw = net.integrate(x0, 1, net.encode(f, s))  # the same head's one-step estimate, no adapter
    var = target(s).var().item()
    err, raw_err = [((x - target(s)) ** 2).mean().item() / var for x in (adapted, raw)]
    print(f"flow_inn@1 with its adapter {err:.4f}, without {raw_err:.4f} (MSE / variance)")
    assert err < 0.07 and err < 0.8 * raw_err
