"""Every VLM family (tiny random-init, built in code) drives every head through VLAPolicy; truncated taps."""

import numpy as np
import pytest
import torch
from batches import SMALL, TASKS, A, B, H, make_batch

from vla_adapter import PolicyConfig, VLAPolicy
from vla_adapter.backbones import TINY_BUILDERS, VLMBackbone
from vla_adapter.backbones.families import find_decoder
from vla_adapter.heads import HEADS

# family -> (builder options, the family's name, the prompt of one sample with two cameras and "open it")
FAMILIES = {
    "tiny-qwen3-vl": (
        {"image_size": 64, "num_hidden_layers": 4, "hidden_size": 64, "head_dim": 16},
        "Qwen3-VL",
        "<|im_start|>user\n" + "<|vision_start|><|image_pad|><|vision_end|>" * 2 + "open it<|im_end|>\n"
        "<|im_start|>assistant\n",
    ),
    "tiny-qwen2.5-vl": (
        {},
        "Qwen2.5-VL",
        "<|im_start|>user\n" + "<|vision_start|><|image_pad|><|vision_end|>" * 2 + "open it<|im_end|>\n"
        "<|im_start|>assistant\n",
    ),
    "tiny-smolvlm": ({}, "Idefics3", "<|im_start|>User:<image><image>open it<end_of_utterance>\nAssistant:"),
    "tiny-paligemma": ({}, "PaliGemma", "<image><image>open it"),
}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module", params=sorted(FAMILIES))
def family(request):
    """(name, model, processor): each family built once for this module."""
    options = FAMILIES[request.param][0]
    model, processor = TINY_BUILDERS[request.param](seed=0, **options)
    return request.param, model, processor


def test_prompt_and_padding(family):
    name, model, processor = family
    backbone = VLMBackbone(model, processor, layers=(-1,))
    assert backbone.family.name == FAMILIES[name][1]
    assert backbone.prompts([2], ["open it"]) == [FAMILIES[name][2]]
    batch = make_batch(with_action=False)
    images = [[batch["observation.images.image"][i], batch["observation.images.wrist_image"][i]] for i in range(B)]
    with torch.no_grad():
        features = backbone.encode(images, TASKS)
        alone = backbone.encode(images[:1], TASKS[:1])
    n_short, n_long = features.mask.sum(1).tolist()
    assert n_short < n_long == features.hidden.shape[2] and not features.mask[0, n_short:].any()
    # the short sample's real positions (image and text) do not depend on the padding or the other sample
    assert alone.hidden.shape[2] == n_short
    torch.testing.assert_close(features.hidden[0, :, :n_short], alone.hidden[0], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("head", sorted(HEADS))
def test_every_head_trains_and_predicts(family, head):
    name, model, processor = family
    torch.manual_seed(0)
    backbone = VLMBackbone(model, processor, layers=(-3, -2, -1))
    cfg = PolicyConfig(backbone=name, head=head, head_options=SMALL[head], horizon=H, n_action_steps=2)
    policy = VLAPolicy(cfg, backbone=backbone).train()
    policy.zero_grad(set_to_none=True)
    loss = policy(make_batch())["loss"]
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in policy.head.parameters())
    layer = find_decoder(model, 4)[0].layers[0]
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in layer.parameters())  # full fine-tuning
    policy.zero_grad(set_to_none=True)
    policy.eval()
    chunk = policy.predict_action_chunk(make_batch(with_action=False), num_steps=2)
    assert chunk.shape == (B, H, A) and torch.isfinite(chunk).all()


@pytest.mark.parametrize("taps", [(1,), (-4, -3), (-2,), (0, 2)])
def test_truncation_skips_layers_and_keeps_taps(family, taps):
    """Layers after the deepest tap do not run, and every tap equals the full model's state at that index."""
    name, model, processor = family
    full = VLMBackbone(model, processor, layers=(0, 1, 2, 3, 4))
    cut = VLMBackbone(model, processor, layers=taps)
    layers = find_decoder(model, 4)[0].layers
    ran = []
    hooks = [layer.register_forward_hook(lambda m, *_, i=i: ran.append(i)) for i, layer in enumerate(layers)]
    inputs = full.prepare([[np.full((64, 64, 3), 100, np.uint8)]], ["open it"])
    try:
        with torch.no_grad():
            reference = full(inputs).hidden  # (1, 5, L, D)
            assert ran == [0, 1, 2, 3]
            ran.clear()
            features = cut(inputs)
    finally:
        for h in hooks:
            h.remove()
    assert ran == list(range(cut.depth)) and cut.depth == max(t % 5 for t in taps)
    assert len(find_decoder(model, 4)[0].layers) == 4  # the model is restored
    torch.testing.assert_close(features.hidden, reference[:, [t % 5 for t in taps]], atol=0, rtol=0)
