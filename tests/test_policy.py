"""VLAPolicy end to end on the tiny Qwen3-VL: two cameras, an instruction, a state; save/load; bad input."""

import json

import batches
import pytest
import torch
from batches import SMALL, A, B, H, S

from vla_adapter import PolicyConfig, VLAPolicy
from vla_adapter.data.normalize import Normalizer
from vla_adapter.heads import HEADS


def stats():
    g = torch.Generator().manual_seed(0)
    return {
        "observation.state": {
            "mean": torch.randn(S, generator=g).tolist(),
            "std": (torch.rand(S, generator=g) + 0.5).tolist(),
        },
        "action": {"mean": torch.randn(A, generator=g).tolist(), "std": (torch.rand(A, generator=g) + 0.5).tolist()},
    }


def make_policy(head="flow_inn", **kw):
    cfg = PolicyConfig(head=head, head_options=SMALL[head], horizon=H, n_action_steps=3, image_size=64, **kw)
    return VLAPolicy(cfg, stats=stats())


def make_batch(b=B, with_action=True):
    return batches.make_batch(b, with_action, pad_last=True)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return make_policy()


def count_backbone_calls(policy):
    calls = {"n": 0}

    def hook(*_):
        calls["n"] += 1

    return calls, policy.backbone.model.register_forward_hook(hook)


def test_forward_trains_backbone_and_head(policy):
    policy.train()
    out = policy(make_batch())
    assert torch.isfinite(out["loss"]) and out["loss"].dim() == 0
    policy.zero_grad()
    out["loss"].backward()
    assert policy.head.net.action_w1.weight.grad.abs().sum() > 0
    q = policy.backbone.model.model.language_model.layers[0].self_attn.q_proj.weight
    assert q.grad is not None and q.grad.abs().sum() > 0
    groups = policy.get_optim_params()
    assert [(g["name"], g["lr"]) for g in groups] == [("backbone", 1e-5), ("head", 1e-4)]
    assert sum(len(g["params"]) for g in groups) == len(list(policy.parameters()))


def test_predict_chunk_runs_backbone_once_and_unnormalizes(policy):
    policy.eval()
    obs = make_batch(with_action=False)
    noise = torch.randn(B, H, A)
    calls, handle = count_backbone_calls(policy)
    chunk = policy.predict_action_chunk(obs, num_steps=10, noise=noise)
    handle.remove()
    assert chunk.shape == (B, H, A) and calls["n"] == 1
    # by hand: features -> head (normalized space) -> unnormalize with the action statistics
    with torch.no_grad():
        features = policy.encode(obs)
        state = (obs["observation.state"] - torch.tensor(stats()["observation.state"]["mean"])) / (
            torch.tensor(stats()["observation.state"]["std"]) + 1e-6
        )
        raw = policy.head.sample_actions(features, state, num_steps=10, noise=noise)
    st = stats()["action"]
    assert torch.allclose(chunk, raw * (torch.tensor(st["std"]) + 1e-6) + torch.tensor(st["mean"]), atol=1e-5)


def test_discrete_action_dims_snap_to_the_values_of_the_data():
    """A gripper command the data hold as a few values (discrete_values finds them) is predicted as the nearest
    of them; the other dims are untouched. (Meta-World reach failed when a predicted 0.05 grab effort, where
    the expert sends 0, slowly closed the fingers and moved the tool centre off the goal.)"""
    from vla_adapter.data.stats import discrete_values

    data = torch.randn(50, A).numpy()
    data[:, 1] = [0.0, 0.6, 1.0] * 16 + [0.0, 1.0]
    data[:, 2] = [-1.0, 1.0] * 25
    values = discrete_values(data)
    assert values == {"1": [0.0, 0.6, 1.0], "2": [-1.0, 1.0]}
    torch.manual_seed(0)
    free, snapped = make_policy().eval(), make_policy(action_values=values).eval()
    obs, noise = make_batch(with_action=False), torch.randn(B, H, A)
    raw, chunk = free.predict_action_chunk(obs, noise=noise), snapped.predict_action_chunk(obs, noise=noise)
    for d, vals in values.items():
        nearest = torch.tensor(vals)[(raw[..., int(d), None] - torch.tensor(vals)).abs().argmin(-1)]
        assert torch.equal(chunk[..., int(d)], nearest)
    assert torch.equal(chunk[..., [0, *range(3, A)]], raw[..., [0, *range(3, A)]])
    with pytest.raises(ValueError, match="action_values: dims"):
        PolicyConfig(action_values={str(A): [0.0, 1.0]})


def test_select_action_queue(policy):
    policy.eval()
    policy.reset()
    obs = make_batch(with_action=False)
    calls, handle = count_backbone_calls(policy)
    actions = [policy.select_action(obs) for _ in range(4)]  # n_action_steps = 3
    assert calls["n"] == 2 and all(a.shape == (B, A) for a in actions)
    policy.reset()
    policy.select_action(obs)
    handle.remove()
    assert calls["n"] == 3  # reset empties the queue


@pytest.mark.parametrize("name", sorted(HEADS))
def test_save_load_round_trip(name, tmp_path):
    torch.manual_seed(0)
    policy = make_policy(name).eval()
    policy.save_pretrained(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"config.json", "model.safetensors", "normalization.json"}
    loaded = VLAPolicy.from_pretrained(tmp_path).eval()
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys()
    assert all(torch.equal(ref[k], got[k]) for k in ref)
    obs, noise = make_batch(with_action=False), torch.randn(B, H, A)
    assert torch.equal(policy.predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise))
    assert loaded.normalizer.to_dict() == policy.normalizer.to_dict()


def test_a_training_step_folder_loads_its_policy(tmp_path):
    """``checkpoints/step-N`` (what a user copies from the training log's folder) loads its ``policy/``."""
    policy = make_policy("pi").eval()
    policy.save_pretrained(tmp_path / "step-000003" / "policy")
    loaded = VLAPolicy.from_pretrained(tmp_path / "step-000003")
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in policy.state_dict().items())
    with pytest.raises(FileNotFoundError, match="is missing"):
        VLAPolicy.from_pretrained(tmp_path)


def test_save_from_a_gathered_state_dict(tmp_path):
    """What the trainer writes under FSDP: the whole weights gathered as separate copies (tied weights too, which
    safetensors would refuse as shared storage and load_model as two names). Written once each, as save_model does."""
    from safetensors.torch import load_file

    torch.manual_seed(0)
    policy = make_policy().eval()
    policy.save_pretrained(tmp_path / "own")
    gathered = {k: v.clone() for k, v in policy.state_dict().items()}  # no storage shared any more
    policy.save_pretrained(tmp_path / "gathered", state_dict=gathered)
    policy.save_pretrained(tmp_path / "shared", state_dict=policy.state_dict())  # tied tensors still shared
    own = load_file(str(tmp_path / "own" / "model.safetensors"))
    assert len(own) < len(gathered)  # the tiny Qwen3-VL ties its embeddings: one name is not written
    for name in ("gathered", "shared"):
        got = load_file(str(tmp_path / name / "model.safetensors"))
        assert len(got) == len(own)  # each tied group once (the name kept may differ: any one loads)
        loaded = VLAPolicy.from_pretrained(tmp_path / name)
        assert all(torch.equal(v, gathered[k]) for k, v in loaded.state_dict().items())


def test_frozen_backbone_gets_no_gradient():
    torch.manual_seed(0)
    policy = make_policy("pi", finetune="frozen")
    out = policy(make_batch())
    out["loss"].backward()
    assert all(p.grad is None for p in policy.backbone.parameters())
    assert all(p.grad is not None for p in policy.head.parameters())
    assert [(g["name"], g["lr"]) for g in policy.get_optim_params()] == [("head", 1e-4)]  # nothing to train


def test_bad_batches(policy):
    batch = make_batch()
    del batch["observation.images.wrist_image"]
    with pytest.raises(ValueError, match=r"missing \['observation.images.wrist_image'\]; it has"):
        policy(batch)
    batch = make_batch()
    batch["action"] = torch.randn(B, H, A + 1)
    with pytest.raises(ValueError, match=r"action must have shape \(2, 4, 7\), got \(2, 4, 8\)"):
        policy(batch)
    batch = make_batch()
    batch["observation.state"] = torch.randn(B, S - 1)
    with pytest.raises(ValueError, match=r"observation.state must have shape \(2, 8\)"):
        policy(batch)
    batch = make_batch()
    batch["action"][1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"action contains NaN or inf \(first at index \[1, 2, 3\]\)"):
        policy(batch)
    batch = make_batch(with_action=False)
    batch["observation.state"][0, 0] = float("inf")
    with pytest.raises(ValueError, match="observation.state contains NaN or inf"):
        policy.predict_action_chunk(batch)
    batch = make_batch(with_action=False)
    del batch["observation.state"]
    with pytest.raises(ValueError, match=r"missing \['observation.state'\]"):
        policy.predict_action_chunk(batch)


def test_python_api_observations(policy):
    """Issue 12 #12: numpy observations are taken (as from a simulator); an empty batch, NaN pixels and bad
    noise get one line."""
    policy.eval()
    obs = make_batch(with_action=False)
    as_numpy = {k: v.numpy() if torch.is_tensor(v) else v for k, v in obs.items()}
    noise = torch.randn(B, H, A)
    assert torch.equal(
        policy.predict_action_chunk(as_numpy, noise=noise), policy.predict_action_chunk(obs, noise=noise)
    )
    empty = {k: v[:0] for k, v in obs.items()}
    with pytest.raises(ValueError, match="the batch is empty"):
        policy.predict_action_chunk(empty)
    bad = dict(obs, **{"observation.images.image": obs["observation.images.image"].float()})
    bad["observation.images.image"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="observation.images.image contains NaN or inf pixels"):
        policy.predict_action_chunk(bad)
    with pytest.raises(ValueError, match=r"noise must have shape \(2, 4, 7\), got \(2, 4, 6\)"):
        policy.predict_action_chunk(obs, noise=torch.randn(B, H, A - 1))
    with pytest.raises(ValueError, match="noise contains NaN"):
        policy.predict_action_chunk(obs, noise=torch.full((B, H, A), float("nan")))


def test_bad_configs_and_checkpoints(policy, tmp_path):
    with pytest.raises(
        ValueError, match="unknown head 'act'.*known heads: diffusion, flow_inn, groot, l1, maniflow, meanflow, pi"
    ):
        VLAPolicy(PolicyConfig(head="act"))
    with pytest.raises(ValueError, match="n_action_steps"):
        PolicyConfig(horizon=4, n_action_steps=5)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VLAPolicy.from_pretrained(tmp_path / "nowhere")
    policy.save_pretrained(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "normalization.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing \['normalization.json'\]"):
        VLAPolicy.from_pretrained(tmp_path / "ckpt")
    policy.save_pretrained(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    meta["format_version"] = 99
    (tmp_path / "old" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version 99"):
        VLAPolicy.from_pretrained(tmp_path / "old")


def test_normalizer_modes_round_trip():
    x = torch.randn(5, 3) * 4 + 2
    st = {
        "k": {
            "mean": [1.0, 2, 3],
            "std": [2.0, 2, 2],
            "min": [-5.0, -5, -5],
            "max": [9.0, 9, 9],
            "q01": [-4.0, -4, -4],
            "q99": [8.0, 8, 8],
        }
    }
    for mode in ("mean_std", "min_max", "quantile", "identity"):
        n = Normalizer(st, {"k": mode}, {"k": [2]})
        y = n.normalize("k", x)
        assert torch.equal(y[:, 2], x[:, 2])  # raw dim untouched
        assert torch.allclose(n.unnormalize("k", y), x, atol=1e-5)
    n = Normalizer(st, {"k": "min_max"})
    assert torch.allclose(n.normalize("k", torch.tensor([[-5.0, 9.0, 2.0]])), torch.tensor([[-1.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match=r"needs statistics \['q01', 'q99'\]"):
        Normalizer({"k": {"mean": [0.0]}}, {"k": "quantile"})
    with pytest.raises(ValueError, match="3 dims but the data has 2"):
        Normalizer(st, {"k": "mean_std"}).normalize("k", torch.zeros(1, 2))


@pytest.mark.parametrize("finetune", ["full", "lora"])
def test_initial_weights_come_from_config_seed_not_the_global_rng(finetune):
    """Two runs of one recipe must start from the same weights, whatever the global RNG holds."""
    from tests.train_tiny import make_policy

    def weights(global_seed: int, **kw) -> dict:
        torch.manual_seed(global_seed)
        return {k: v.clone() for k, v in make_policy("flow_inn", finetune=finetune, **kw).state_dict().items()}

    a, b, other = weights(1), weights(2), weights(1, seed=7)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    head = [k for k in a if k.startswith("head.") and a[k].dim() > 1]
    assert head and any(not torch.equal(a[k], other[k]) for k in head)  # config.seed does change the head
    if finetune == "lora":
        lora = [k for k in a if "lora_A" in k]
        assert lora and any(not torch.equal(a[k], other[k]) for k in lora)
    torch.manual_seed(3)
    before = torch.rand(1)
    torch.manual_seed(3)
    make_policy("pi")
    assert torch.equal(torch.rand(1), before)  # building a policy leaves the caller's RNG alone


def test_inn_permutation_follows_config_seed():
    """The 'permute' partition is drawn with the head's weights: from PolicyConfig.seed, not a fixed seed of 0."""

    def splits(seed: int) -> list[torch.Tensor]:
        opts = {**SMALL["flow_inn"], "inn_partition": "permute"}
        cfg = PolicyConfig(head="flow_inn", head_options=opts, horizon=H, n_action_steps=3, image_size=64, seed=seed)
        inn = VLAPolicy(cfg, stats=stats()).head.inn
        return [getattr(inn, f"keep_{i}") for i in range(len(inn.nets))]

    a, again, other = splits(0), splits(0), splits(1)
    assert all(torch.equal(x, y) for x, y in zip(a, again, strict=True))
    assert any(not torch.equal(x, y) for x, y in zip(a, other, strict=True))


@pytest.mark.parametrize("head", ["flow_inn", "diffusion"])
def test_a_generator_gives_the_noise_the_global_seed_gave_and_leaves_the_global_rng_alone(head):
    """The evaluator's per-episode torch.Generator: the same chunk as seeding the global RNG with that seed did
    (so results of older evaluations stay reproducible), another seed another chunk, the caller's RNG untouched;
    timing is filled only when asked for."""
    torch.manual_seed(0)
    policy = make_policy(head).eval()
    obs = make_batch(with_action=False)
    torch.manual_seed(5)
    seeded = policy.predict_action_chunk(obs, num_steps=2)
    torch.manual_seed(11)
    before = torch.get_rng_state()
    timing: dict = {}
    drawn = policy.predict_action_chunk(obs, num_steps=2, generator=torch.Generator().manual_seed(5), timing=timing)
    assert torch.equal(drawn, seeded) and torch.equal(torch.get_rng_state(), before)
    other = policy.predict_action_chunk(obs, num_steps=2, generator=torch.Generator().manual_seed(6))
    assert not torch.allclose(other, seeded)
    assert set(timing) == {"backbone_ms", "head_ms"} and min(timing.values()) > 0
    policy.reset()
    first = policy.select_action(obs, num_steps=2, generator=torch.Generator().manual_seed(5))
    assert torch.equal(first, seeded[:, 0])
