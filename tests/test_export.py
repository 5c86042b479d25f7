import json
import shutil

import jax
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from jaxclip.clip.model import apply_clip
from jaxclip.clip.run import load_clip_run
from policy_bridge.models.ast_model import load_ast
from policy_bridge.models.torch_mapping import AudioVideoProjections
from policy_bridge.models.torch_prior import CVAE
from prior.model import decode, sample_goal
from prior.training import load_prior_run
from tests.ast_fixtures import small_hf_ast
from tests.conftest import assert_clean_failure, export_args
from tests.original_layout import original_full_avclip

ENCODER_PREFIXES = ("vision_encoder.", "temporal_encoder.", "audio_encoder.")


def relative_error(ours, theirs) -> float:
    ours, theirs = np.asarray(ours), theirs.detach().numpy()
    return float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))


def torch_projections(config) -> AudioVideoProjections:
    return AudioVideoProjections(hidden=config.audio.hidden_dim, num_layers=config.audio.num_layers)


@pytest.mark.parametrize("train", [False, True])
def test_avclip_export_loads_strict_and_matches_jax(exported, pipeline, train):
    config, _, state, _ = load_clip_run(pipeline["clip"])
    module = torch_projections(config)
    checkpoint = torch.load(exported / "avclip.pth", weights_only=True)
    module.load_state_dict(checkpoint["state_dict"], strict=True)
    assert checkpoint["state_dict"]["audio_projection.bn.num_batches_tracked"].dtype == torch.int64
    rng = np.random.default_rng(0)
    audio = rng.normal(-4, 2, size=(16, 527)).astype(np.float32)
    video = rng.normal(size=(16, 512)).astype(np.float32)
    ours_audio, ours_video, _ = apply_clip(
        state["params"], state["model_state"], audio, video, config, train=train
    )
    module.train(train)
    with torch.no_grad():
        theirs_audio = module.audio_projection(torch.from_numpy(audio))
        theirs_video = module.video_projection(torch.from_numpy(video))
    assert relative_error(ours_audio, theirs_audio) <= 1e-5
    assert relative_error(ours_video, theirs_video) <= 1e-5
    np.testing.assert_allclose(
        float(module.logit_scale.detach()), float(state["params"]["logit_scale"])
    )


def test_prior_export_matches_jax_deterministic_and_with_the_same_z(exported, pipeline):
    config, _, params, _ = load_prior_run(pipeline["prior"])
    module = CVAE(hidden_dim=config.hidden_dim, latent_dim=config.latent_dim)
    module.load_state_dict(
        torch.load(exported / "audio_prior.pth", weights_only=True)["state_dict"], strict=True
    )
    condition = np.random.default_rng(1).normal(size=(8, 512)).astype(np.float32)
    ours = sample_goal(params, condition, config)
    assert relative_error(ours, module.sample(torch.from_numpy(condition), True)) <= 1e-5
    z = np.array(jax.random.normal(jax.random.PRNGKey(2), (8, config.latent_dim)))
    with torch.no_grad():
        theirs = module.decode(torch.from_numpy(z), torch.from_numpy(condition))
    assert relative_error(decode(params, z, condition, config), theirs) <= 1e-5


def test_safetensors_copies_and_manifest(exported, pipeline):
    torch_sd = torch.load(exported / "avclip.pth", weights_only=True)["state_dict"]
    safe_sd = load_file(str(exported / "avclip.safetensors"))
    assert torch_sd.keys() == safe_sd.keys()
    assert all(torch.equal(torch_sd[k], safe_sd[k]) for k in torch_sd)
    manifest = json.loads((exported / "manifest.json").read_text())
    assert manifest["avclip"]["shapes"]["audio_projection.linear_0.weights"] == [32, 527]
    assert manifest["audio_prior"]["shapes"]["encoder.0.weight"] == [32, 1024]
    assert manifest["version"] and manifest["avclip"]["data_fingerprint"]


def fake_original_checkpoint(path, hidden=32, num_layers=3, **changes):
    """A full original-layout AV-CLIP checkpoint (tests/original_layout.py), saved to ``path``."""
    sd = original_full_avclip(hidden, num_layers)
    sd.update(changes)
    torch.save({"state_dict": sd}, path)
    return sd


def test_exported_tensors_have_the_original_shapes_and_dtypes(exported):
    ours = torch.load(exported / "avclip.pth", weights_only=True)["state_dict"]
    original = original_full_avclip(hidden=32, num_layers=3)
    projection_keys = {k for k in original if not k.startswith(ENCODER_PREFIXES)}
    assert set(ours) == projection_keys
    for key in projection_keys:
        assert ours[key].shape == original[key].shape, key
        assert ours[key].dtype == original[key].dtype, key
    assert ours["logit_scale"].dim() == 0
    assert ours["audio_projection.bn.num_batches_tracked"].dim() == 0
    assert ours["video_projection.bn.num_batches_tracked"].dtype == torch.int64


def test_base_checkpoint_gets_our_projections(cli, exported, pipeline, tmp_path):
    base = tmp_path / "original.pth"
    base_sd = fake_original_checkpoint(base)
    out = tmp_path / "drop_in"
    result = cli(*export_args(pipeline, out, "--base-checkpoint", base, "--bare-state-dict"))
    assert result.code == 0, result.err
    merged = torch.load(out / "avclip.pth", weights_only=True)["state_dict"]
    assert set(merged) == set(base_sd)
    ours = torch.load(exported / "avclip.pth", weights_only=True)["state_dict"]
    for key, tensor in merged.items():
        expected = base_sd[key] if key.startswith(ENCODER_PREFIXES) else ours[key]
        assert torch.equal(tensor, expected), key
        assert tensor.shape == base_sd[key].shape and tensor.dtype == base_sd[key].dtype, key
    assert any(key.startswith("audio_encoder.v.blocks.") for key in merged)
    bare = torch.load(out / "audio_prior.pth", weights_only=True)
    assert "encoder.0.weight" in bare and "state_dict" not in bare


def test_goal_takes_the_ast_from_a_full_original_avclip(tmp_path):
    reference = small_hf_ast(max_length=128, seed=4)
    path = tmp_path / "avclip.pth"
    torch.save({"state_dict": original_full_avclip(32, 3, ast=reference)}, path)
    converted = load_ast(path)
    features = torch.randn(2, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(
            converted(input_values=features).logits,
            reference(input_values=features).logits,
            rtol=1e-5,
            atol=1e-5,
        )


def test_base_checkpoint_with_wrong_shape_or_unknown_key(cli, exported, pipeline, tmp_path):
    export = ["export", "--clip", pipeline["clip"], "--prior", pipeline["prior"]]
    cases = {
        "shape": ({"video_projection.linear_2.weights": torch.zeros(5, 5)}, ["linear_2", "shape"]),
        "unknown": (
            {"audio_projection.linear_10.weights": torch.zeros(5, 5)},
            ["unknown in base", "linear_10"],
        ),
        "scalar": ({"logit_scale": torch.zeros(1)}, ["logit_scale", "shape"]),
        "dtype": (
            {"audio_projection.bn.num_batches_tracked": torch.tensor(3, dtype=torch.int32)},
            ["num_batches_tracked", "dtype"],
        ),
        "stranger": ({"decoder.0.weight": torch.zeros(2)}, ["not an original AV-CLIP", "decoder"]),
    }
    for name, (changes, fragments) in cases.items():
        base = tmp_path / f"{name}.pth"
        fake_original_checkpoint(base, **changes)
        result = cli(*export, "--out", tmp_path / name, "--base-checkpoint", base)
        assert_clean_failure(result, *fragments)
    missing = tmp_path / "missing.pth"
    sd = fake_original_checkpoint(missing)
    del sd["video_projection.w_avg"]
    torch.save({"state_dict": sd}, missing)
    result = cli(*export, "--out", tmp_path / "missing", "--base-checkpoint", missing)
    assert_clean_failure(result, "missing in base", "video_projection.w_avg")
    projection_only = tmp_path / "projection_only.pth"
    torch.save(torch.load(exported / "avclip.pth", weights_only=True), projection_only)
    result = cli(*export, "--out", tmp_path / "p", "--base-checkpoint", projection_only)
    assert_clean_failure(result, "no vision_encoder")
    for name in [*cases, "missing", "p"]:
        assert not (tmp_path / name).exists()


class Payload:
    """A non-tensor object: weights_only=True must refuse to unpickle it."""


def test_output_path_blocked_by_a_file(cli, pipeline, tmp_path):
    blocker = tmp_path / "bridge"
    blocker.write_text("not a directory")
    result = cli(*export_args(pipeline, blocker))
    assert_clean_failure(result, "bridge")
    assert blocker.read_text() == "not a directory"


def test_pickle_as_base_checkpoint_and_wrong_run_kind(cli, pipeline, tmp_path):
    evil = tmp_path / "evil.pth"
    torch.save({"state_dict": Payload()}, evil)
    result = cli(*export_args(pipeline, tmp_path / "o", "--base-checkpoint", evil))
    assert_clean_failure(
        result,
        f"{evil}: not a safe torch checkpoint: it holds a pickled Python object "
        "(tests.test_export.Payload)",
    )
    assert "\x1b" not in result.err and "trust" not in result.err  # None of torch's advice.
    result = cli(
        "export", "--clip", pipeline["prior"], "--prior", pipeline["prior"], "--out", tmp_path / "o"
    )
    assert_clean_failure(result, "expected a 'clip' run")
    unfinished = tmp_path / "unfinished"
    shutil.copytree(pipeline["prior"], unfinished)
    record = json.loads((unfinished / "run.json").read_text())
    (unfinished / "run.json").write_text(json.dumps({**record, "finished": False}))
    result = cli(
        "export", "--clip", pipeline["clip"], "--prior", unfinished, "--out", tmp_path / "o"
    )
    assert_clean_failure(result, "has not finished")
    assert not (tmp_path / "o").exists()
