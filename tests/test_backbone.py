"""VLMBackbone on the tiny random-init Qwen3-VL: real model, real tokenizer, no mocks."""

import time

import numpy as np
import pytest
import torch

from vla_adapter.backbones import VLMBackbone, build_tiny_qwen3_vl, tiny_qwen3_vl_config
from vla_adapter.backbones.tiny import SPECIAL_TOKEN_IDS
from vla_adapter.heads.base import BackboneFeatures

SHORT = "open the drawer"
LONG = "pick up the black bowl between the plate and the ramekin and place it on the plate"


@pytest.fixture(scope="module")
def tiny():
    return build_tiny_qwen3_vl(seed=0)


@pytest.fixture(scope="module")
def backbone(tiny):
    model, processor = tiny
    return VLMBackbone(model, processor, layers=(-3, -2, -1))


def camera_batch(seed=0):
    """B=2 samples, two cameras each: a 128x128 uint8 HWC numpy image and a 96x128 float CHW torch image."""
    rng = np.random.default_rng(seed)
    return [
        [rng.integers(0, 256, (128, 128, 3), dtype=np.uint8), torch.from_numpy(rng.random((3, 96, 128)).astype("f4"))]
        for _ in range(2)
    ]


def test_tokenizer_ids_match_model_config(tiny):
    model, processor = tiny
    tok = processor.tokenizer
    assert tok.convert_tokens_to_ids("<|image_pad|>") == model.config.image_token_id == 151655
    assert tok.convert_tokens_to_ids("<|vision_start|>") == model.config.vision_start_token_id
    assert tok.convert_tokens_to_ids("<|vision_end|>") == model.config.vision_end_token_id
    assert tok.convert_tokens_to_ids(list(SPECIAL_TOKEN_IDS)) == list(SPECIAL_TOKEN_IDS.values())
    # tied embeddings: no separate lm_head matrix
    assert model.lm_head.weight.data_ptr() == model.get_input_embeddings().weight.data_ptr()


def test_prompt_format(backbone):
    (text,) = backbone.prompts([2], ["open it"])
    image = "<|vision_start|><|image_pad|><|vision_end|>"
    assert text == f"<|im_start|>user\n{image}{image}open it<|im_end|>\n<|im_start|>assistant\n"


def test_feature_shapes_and_padding(backbone):
    images = camera_batch()
    inputs = backbone.prepare(images, [SHORT, LONG])
    # 128x128 -> 8x8 patches -> 16 tokens; 96x128 -> resized to 128x160 -> 8x10 patches -> 20 tokens
    assert inputs["image_grid_thw"].tolist() == [[1, 8, 8], [1, 8, 10]] * 2
    num_image_tokens = (inputs["input_ids"] == SPECIAL_TOKEN_IDS["<|image_pad|>"]).sum(1)
    assert num_image_tokens.tolist() == [36, 36]

    with torch.no_grad():
        backbone(inputs)  # warm-up
        start = time.perf_counter()
        features = backbone(inputs)
        elapsed = time.perf_counter() - start
    length = inputs["input_ids"].shape[1]
    # not asserted: on a shared 2-core machine 2 torch threads are ~25x slower than 1 while another process is busy
    print(f"\ntiny Qwen3-VL forward, B=2, L={length}: {elapsed * 1e3:.1f} ms ({torch.get_num_threads()} threads)")

    assert isinstance(features, BackboneFeatures)
    assert features.hidden.shape == (2, 3, length, backbone.hidden_size) == (2, 3, length, 128)
    assert features.mask.dtype == torch.bool and features.mask.shape == (2, length)
    assert torch.isfinite(features.hidden).all()
    n_short, n_long = features.mask.sum(1).tolist()
    assert n_short < n_long == length
    assert not features.mask[0, n_short:].any() and features.mask[0, :n_short].all()  # right padding

    # The real positions of the short sample do not depend on the padding or on the other sample.
    with torch.no_grad():
        alone = backbone.encode(images[:1], [SHORT])
    assert alone.hidden.shape[2] == n_short
    torch.testing.assert_close(features.hidden[0, :, :n_short], alone.hidden[0], atol=1e-4, rtol=1e-4)


def test_taps_index_hidden_states(backbone):
    model = backbone.model
    inputs = backbone.prepare(camera_batch()[:1], [SHORT])
    taps = VLMBackbone(model, backbone.processor, layers=(0, 1, -1))
    with torch.no_grad():
        features = taps(inputs)
        embeds = model.get_input_embeddings()(inputs["input_ids"])  # (1, L, D)
    text = inputs["input_ids"][0] != SPECIAL_TOKEN_IDS["<|image_pad|>"]
    # tap 0 = the embedding output (at text positions; image positions hold the vision features)
    torch.testing.assert_close(features.hidden[0, 0][text], embeds[0][text])
    # tap -1 is after the final norm (RMS ~ 1 with the norm's unit init); tap 1 is the raw residual stream
    rms = features.hidden[0].pow(2).mean(-1).sqrt().mean(-1)  # (K,)
    assert abs(rms[2].item() - 1.0) < 0.05 and rms[1].item() < 0.5


def test_tap_validation(tiny):
    model, processor = tiny
    with pytest.raises(ValueError, match="out of range for a model with 4 decoder layers"):
        VLMBackbone(model, processor, layers=(-1, 5))
    with pytest.raises(ValueError, match="out of range"):
        VLMBackbone(model, processor, layers=(-6,))
    with pytest.raises(ValueError, match="at least one tap"):
        VLMBackbone(model, processor, layers=())
    ok = VLMBackbone(model, processor, layers=(-5, 0, 4))
    assert ok.layers == (-5, 0, 4) and ok.num_layers == 4 and ok.num_taps == 3


def test_input_errors(backbone):
    images = camera_batch()
    with pytest.raises(ValueError, match="one image list per instruction"):
        backbone.prepare(images, [SHORT])
    with pytest.raises(ValueError, match=r"float images must be in \[0, 1\]"):
        backbone.prepare([[images[0][1] * 255.0]], [SHORT])
    with pytest.raises(ValueError, match="list of B strings"):
        backbone.prepare(images[:1], SHORT)


def test_build_is_deterministic_and_rebuilds_from_config():
    from transformers import AutoModelForImageTextToText, Qwen3VLConfig

    rng_before = torch.random.get_rng_state()
    a, _ = build_tiny_qwen3_vl(seed=3, num_hidden_layers=2, vision_depth=1)
    b, _ = build_tiny_qwen3_vl(seed=3, num_hidden_layers=2, vision_depth=1)
    c, _ = build_tiny_qwen3_vl(seed=4, num_hidden_layers=2, vision_depth=1)
    assert torch.equal(torch.random.get_rng_state(), rng_before)  # the caller's RNG is left alone
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert a.config.get_text_config().num_hidden_layers == 2 and a.config.vision_config.depth == 1

    # a saved policy rebuilds the architecture from the config dict alone
    config = Qwen3VLConfig.from_dict(tiny_qwen3_vl_config(num_hidden_layers=2, vision_depth=1).to_dict())
    rebuilt = AutoModelForImageTextToText.from_config(config)
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {k: v.shape for k, v in sa.items()}


def test_override_errors():
    with pytest.raises(ValueError, match="did you mean 'num_hidden_layers'"):
        tiny_qwen3_vl_config(num_hidden_layer=2)
    with pytest.raises(ValueError, match="must be < vision_depth"):
        tiny_qwen3_vl_config(vision_depth=1, vision_deepstack_visual_indexes=[1])
    with pytest.raises(ValueError, match="must sum to head_dim / 2"):
        tiny_qwen3_vl_config(mrope_section=[8, 8, 8])


def test_gradient_flows_to_backbone(backbone):
    model = backbone.model
    model.zero_grad(set_to_none=True)
    features = backbone.encode(camera_batch(), [SHORT, LONG])
    loss = (features.hidden * features.mask[:, None, :, None]).pow(2).mean()
    loss.backward()
    decoder = model.model.language_model.layers[0].self_attn.q_proj.weight
    vision = model.model.visual.blocks[0].attn.qkv.weight
    for name, param in [("decoder q_proj", decoder), ("vision qkv", vision)]:
        assert param.grad is not None and param.grad.abs().sum() > 0, f"no gradient reached the {name}"
    model.zero_grad(set_to_none=True)


def test_from_pretrained_local_folder_and_missing_hub_id(tiny, tmp_path):
    model, processor = tiny
    model.save_pretrained(tmp_path)
    loaded = VLMBackbone.from_pretrained(str(tmp_path), processor=processor, layers=(-1,))
    original, reloaded = model.state_dict(), loaded.model.state_dict()
    assert original.keys() == reloaded.keys() and all(torch.equal(original[k], reloaded[k]) for k in original)
    with pytest.raises(OSError, match="cannot reach hub id 'no-such-org/no-such-model' offline"):
        VLMBackbone.from_pretrained("no-such-org/no-such-model", local_files_only=True)


class LogitsOnly(torch.nn.Module):
    """A VLM whose forward drops hidden_states (as a model that ignores output_hidden_states would)."""

    def __init__(self, model):
        super().__init__()
        self.inner, self.config = model, model.config

    def forward(self, **kwargs):
        return {"logits": self.inner(**kwargs).logits}


def test_model_without_hidden_states_and_remote_code_errors(tiny, tmp_path):
    model, processor = tiny
    backbone = VLMBackbone(LogitsOnly(model), processor, layers=(-1,))
    with pytest.raises(RuntimeError, match="LogitsOnly returned no hidden_states with output_hidden_states=True"):
        backbone.encode(camera_batch()[:1], [SHORT])
    (tmp_path / "config.json").write_text(
        '{"model_type": "tiny_custom_vlm", "auto_map": {"AutoConfig": "configuration_tiny.TinyConfig", '
        '"AutoModelForImageTextToText": "modeling_tiny.TinyModel"}}'
    )
    with pytest.raises(ValueError, match="ships its own model code; read it, then pass trust_remote_code=True"):
        VLMBackbone.from_pretrained(str(tmp_path))


def test_runaway_instructions_are_cut(backbone):
    """Issue 12 #12: an instruction past MAX_INSTRUCTION_TOKENS is cut to them (same tokens, same features as the
    cut text); a normal one is untouched."""
    from vla_adapter.backbones.vlm import MAX_INSTRUCTION_TOKENS

    assert backbone.capped(LONG) == LONG
    runaway = " ".join(["pick up the bowl"] * 400)
    cut = backbone.capped(runaway)
    tok = backbone.processor.tokenizer
    assert len(tok(cut, add_special_tokens=False)["input_ids"]) == MAX_INSTRUCTION_TOKENS
    images = camera_batch()[:1]
    a, b = backbone.prepare(images, [runaway]), backbone.prepare(images, [cut])
    assert torch.equal(a["input_ids"], b["input_ids"])
