"""MineCLIP's video encoder against independent implementations, and its checkpoint layouts."""

import pytest
import torch

from jaxclip.errors import UserInputError
from policy_bridge.models.mineclip_checkpoint import load_mineclip, video_encoder_from_state
from policy_bridge.models.mineclip_model import TemporalTransformer, VisionTransformer
from tests.mineclip_fixtures import (
    hf_vision,
    official_attn_checkpoint,
    openai_layout,
    xtransformers_pooling,
)
from tests.original_layout import original_full_avclip


def test_image_encoder_matches_hf_clip_vision_with_projection():
    reference = hf_vision(width=64, layers=2, image_size=32)  # A square 2x2 grid.
    ours = VisionTransformer(width=64, layers=2, output_dim=512, patch=16, grid=(2, 2))
    ours.load_state_dict(openai_layout(reference), strict=True)
    pixels = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        expected = reference(pixel_values=pixels).image_embeds
        torch.testing.assert_close(ours(pixels), expected, rtol=1e-5, atol=1e-5)


def test_pooling_matches_x_transformers_0_27_1_then_the_mean():
    reference = xtransformers_pooling(depth=2)
    ours = TemporalTransformer(dim=512, depth=2, heads=8, max_seq_len=32).eval()
    ours.load_state_dict(reference.state_dict(), strict=True)
    x = torch.randn(2, 16, 512)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), reference(x).mean(dim=1), rtol=1e-5, atol=1e-5)


def test_official_attn_pth_loads_and_normalises_frames(tmp_path):
    checkpoint = official_attn_checkpoint()
    path = tmp_path / "attn.pth"
    torch.save(checkpoint, path)
    encoder = load_mineclip(path)
    frames = torch.randint(0, 256, (2, 16, 160, 256, 3), dtype=torch.uint8)
    with torch.no_grad():
        video = encoder.encode_video(frames)
    assert video.shape == (2, 512)
    # By hand: /255, MineCLIP's mean and std, then the HF-built image tower and x-transformers.
    state = checkpoint["state_dict"]
    prefix = "model.clip_model.vision_model."
    image = VisionTransformer(width=64, layers=1)
    image.load_state_dict({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})
    pooling = xtransformers_pooling(depth=1)
    x = frames.flatten(0, 1).permute(0, 3, 1, 2).float() / 255
    # MC_IMAGE_MEAN and MC_IMAGE_STD of MineDojo/MineCLIP's mineclip/mineclip/base.py, RGB.
    mean = torch.tensor([0.3331, 0.3245, 0.3051]).view(1, 3, 1, 1)
    std = torch.tensor([0.2439, 0.2493, 0.2873]).view(1, 3, 1, 1)
    x = (x - mean) / std
    with torch.no_grad():
        expected = pooling(image(x).view(2, 16, 512)).mean(dim=1)
    torch.testing.assert_close(video, expected, rtol=1e-5, atol=1e-5)


def test_original_avclip_gives_the_video_encoder_too(tmp_path):
    official = official_attn_checkpoint(seed=3)["state_dict"]
    full = original_full_avclip(hidden=16, num_layers=2)
    full = {k: v for k, v in full.items() if not k.startswith(("vision_", "temporal_"))}
    for key, value in official.items():
        if key.startswith("model.clip_model.vision_model."):
            full["vision_encoder." + key.removeprefix("model.clip_model.vision_model.")] = value
        if key.startswith("model.temporal_encoder."):
            full[key.removeprefix("model.")] = value
    path = tmp_path / "avclip.pth"
    torch.save({"state_dict": full}, path)
    from_avclip, from_official = load_mineclip(path), video_encoder_from_state(official, "attn")
    frames = torch.randint(0, 256, (1, 16, 160, 256, 3), dtype=torch.uint8)
    with torch.no_grad():
        torch.testing.assert_close(
            from_avclip.encode_video(frames), from_official.encode_video(frames)
        )


@pytest.mark.parametrize(
    "change, fragment",
    [
        (
            lambda s: s.pop("model.clip_model.vision_model.ln_post.weight"),
            "ln_post.weight is missing",
        ),
        (
            lambda s: s.__setitem__(
                "model.clip_model.vision_model.pos_embed", torch.zeros(197, 64)
            ),
            "pos_embed has shape (197, 64), expected (161, 64)",
        ),
        (
            lambda s: s.__setitem__(
                "model.temporal_encoder.attn.model.extra.weight", torch.zeros(1)
            ),
            "unexpected key model.temporal_encoder.attn.model.extra.weight",
        ),
    ],
)
def test_a_checkpoint_that_does_not_fit_names_the_first_offending_key(change, fragment):
    state = official_attn_checkpoint()["state_dict"]
    change(state)
    with pytest.raises(UserInputError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        video_encoder_from_state(state, "attn.pth")


def test_a_file_of_neither_layout_is_refused():
    with pytest.raises(UserInputError, match="neither an official MineCLIP"):
        video_encoder_from_state({"encoder.0.weight": torch.zeros(1)}, "x.pth")
