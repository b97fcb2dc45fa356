"""Fine-tuning modes on the tiny Qwen3-VL: LoRA (what trains, what is saved), optimizer groups, gradient
checkpointing, attention implementation and dtype options."""

import pytest
import torch
from batches import A, B, H, make_batch
from safetensors.torch import load_file

from vla_adapter import PolicyConfig, VLAPolicy
from vla_adapter.backbones import TINY, TINY_BUILDERS, VLMBackbone
from vla_adapter.backbones.families import find_decoder
from vla_adapter.backbones.lora import lora_module_names

TINY_OPTIONS = {"num_hidden_layers": 2, "hidden_size": 64, "head_dim": 16, "vision_depth": 1}
HEAD = {"width": 32, "num_layers": 2}  # a small pi head


pytestmark = pytest.mark.usefixtures("one_thread")


def config(**kw) -> PolicyConfig:
    return PolicyConfig(
        head="pi",
        head_options=HEAD,
        horizon=H,
        n_action_steps=H,
        image_size=64,
        layers=[-2, -1],
        backbone_options=TINY_OPTIONS,
        **kw,
    )


@pytest.fixture(scope="module")
def lora_policy():
    torch.manual_seed(0)
    return VLAPolicy(config(finetune="lora", lora_rank=4, backbone_lr=2e-5, head_lr=3e-4))


def test_lora_trains_only_adapters_and_head(lora_policy):
    policy = lora_policy.train()
    trainable = [n for n, p in policy.backbone.named_parameters() if p.requires_grad]
    assert trainable and all(".lora_A." in n or ".lora_B." in n for n in trainable)
    assert not any("visual" in n for n in trainable)  # the vision tower is left alone by default
    adapted = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable}
    assert adapted == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}

    policy.zero_grad(set_to_none=True)
    policy(make_batch())["loss"].backward()
    got_grad = {n for n, p in policy.named_parameters() if p.grad is not None}
    assert got_grad == {f"backbone.{n}" for n in trainable} | {f"head.{n}" for n, _ in policy.head.named_parameters()}
    lora_b = [p for n, p in policy.backbone.named_parameters() if ".lora_B." in n]
    assert all(p.grad.abs().sum() > 0 for p in lora_b)  # B starts at zero, so its gradient is the informative one

    groups = policy.get_optim_params()
    assert [(g["name"], g["lr"]) for g in groups] == [("backbone", 2e-5), ("head", 3e-4)]
    assert {id(p) for p in groups[0]["params"]} == {
        id(p) for n, p in policy.backbone.named_parameters() if n in trainable
    }
    policy.zero_grad(set_to_none=True)


def test_lora_saves_adapters_and_head_and_reloads_on_the_base(lora_policy, tmp_path):
    policy = lora_policy.train()
    optimizer = torch.optim.AdamW(policy.get_optim_params())
    policy(make_batch())["loss"].backward()
    optimizer.step()  # the adapters now change the backbone's output
    policy.zero_grad(set_to_none=True)
    policy.eval()
    policy.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "model.safetensors")
    backbone_keys = [k for k in saved if k.startswith("backbone.")]
    assert backbone_keys and all(".lora_" in k for k in backbone_keys)  # no frozen base weight is written
    assert any(k.startswith("head.") for k in saved)
    n_saved = sum(v.numel() for v in saved.values())
    n_total = sum(p.numel() for p in policy.parameters())
    assert n_saved < 0.1 * n_total, (n_saved, n_total)

    loaded = VLAPolicy.from_pretrained(tmp_path).eval()
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)  # base rebuilt from the seed
    obs, noise = make_batch(with_action=False), torch.randn(B, H, A)
    torch.testing.assert_close(
        policy.predict_action_chunk(obs, noise=noise), loaded.predict_action_chunk(obs, noise=noise)
    )


def test_lora_target_errors(lora_policy):
    model = lora_policy.backbone.base_model
    with pytest.raises(ValueError, match=r"LoRA targets \['nope'\] match no linear module of Qwen3VL"):
        lora_module_names(model, ["nope"], include_vision=False)
    with pytest.raises(ValueError, match="match no linear module .* outside the vision tower"):
        lora_module_names(model, ["qkv"], include_vision=False)  # Qwen3-VL's vision blocks use a fused qkv
    names = lora_module_names(model, ["qkv"], include_vision=True)
    assert names and all(n.startswith("model.visual.") for n in names)
    with pytest.raises(ValueError, match="lora_targets / lora_vision need finetune='lora'"):
        PolicyConfig(lora_targets=["q_proj"])
    with pytest.raises(ValueError, match="gradient_checkpointing needs finetune 'lora' or 'full', got 'frozen'"):
        PolicyConfig(finetune="frozen", gradient_checkpointing=True)
    with pytest.raises(ValueError, match="dtype must be one of"):
        PolicyConfig(dtype="fp8")


def test_gradient_checkpointing_recomputes_and_matches():
    """Checkpointing reruns every decoder layer in backward (that is the memory saving: see
    eval/backbone_modes.py for the measurement) and gives the same loss and gradients."""
    results = []
    for checkpointing in (False, True):
        torch.manual_seed(0)
        policy = VLAPolicy(config(gradient_checkpointing=checkpointing)).train()
        layers = find_decoder(policy.backbone.model, 2)[0].layers
        calls = []
        # transformers checkpoints a layer's forward, inside its hooks: count the attention module in it
        hooks = [layer.self_attn.register_forward_hook(lambda *_, c=calls: c.append(1)) for layer in layers]
        loss = policy(make_batch())["loss"]
        forward_calls = len(calls)
        loss.backward()
        for h in hooks:
            h.remove()
        grad = layers[0].self_attn.q_proj.weight.grad.clone()
        results.append((loss.detach(), grad, forward_calls, len(calls)))
    (loss0, grad0, fwd0, all0), (loss1, grad1, fwd1, all1) = results
    assert fwd0 == fwd1 == 2 and all0 == 2 and all1 == 4  # the two layers run again during backward
    torch.testing.assert_close(loss0, loss1)
    torch.testing.assert_close(grad0, grad1, atol=1e-6, rtol=1e-4)


def test_attn_implementation_is_honoured_and_dtype():
    model, processor = TINY_BUILDERS[TINY](seed=0, image_size=64, attn_implementation="eager", **TINY_OPTIONS)
    assert model.config._attn_implementation == "eager"
    assert model.config.get_text_config()._attn_implementation == "eager"
    sdpa, _ = TINY_BUILDERS[TINY](seed=0, image_size=64, attn_implementation="sdpa", **TINY_OPTIONS)
    assert sdpa.config._attn_implementation == "sdpa"
    batch = make_batch(with_action=False)
    images = [[batch["observation.images.image"][i], batch["observation.images.wrist_image"][i]] for i in range(B)]
    with torch.no_grad():
        eager_features = VLMBackbone(model, processor).encode(images, batch["task"])
        sdpa_features = VLMBackbone(sdpa, processor).encode(images, batch["task"])
    real = eager_features.mask[:, None, :, None]
    torch.testing.assert_close(eager_features.hidden * real, sdpa_features.hidden * real, atol=1e-4, rtol=1e-4)

    if not torch.cuda.is_available():
        assert PolicyConfig().torch_dtype() == torch.float32  # 'auto' on a CPU
    policy = VLAPolicy(config(dtype="bfloat16"))
    assert policy.backbone.dtype == torch.bfloat16 and next(policy.head.parameters()).dtype == torch.float32
    assert torch.isfinite(policy(make_batch())["loss"])
