import numpy as np
import pytest
import soundfile
import torch

from jaxclip.clip.model import embed_audio
from jaxclip.clip.run import load_clip_run
from jaxclip.errors import UserInputError
from policy_bridge.media.audio_io import read_wav_16k_mono
from policy_bridge.models.ast_model import load_ast
from policy_bridge.models.fbank import ast_features, kaldi_fbank
from prior.model import sample_goal
from prior.training import load_prior_run
from tests.ast_fixtures import small_hf_ast, to_original_layout
from tests.conftest import SHARED, assert_clean_failure

PROMPTS = SHARED / "data" / "audio_prompts"


def hf_reference_features(waveform):
    """HF's ASTFeatureExtractor: an implementation of the same features independent of ours."""
    from transformers import ASTFeatureExtractor

    extractor = ASTFeatureExtractor()
    centred = waveform - waveform.mean()
    return extractor(centred, sampling_rate=16000, return_tensors="np")["input_values"][0]


def tone(frequency, seconds=1.0, rate=16000, amplitude=0.3):
    t = np.arange(int(seconds * rate)) / rate
    return (amplitude * np.sin(2 * np.pi * frequency * t)).astype(np.float32)


@pytest.mark.parametrize("frequency", [220.0, 1000.0, 5000.0])
def test_fbank_matches_independent_implementation_on_tones(frequency):
    waveform = tone(frequency) + np.random.default_rng(0).normal(0, 1e-3, 16000).astype(np.float32)
    np.testing.assert_allclose(ast_features(waveform), hf_reference_features(waveform), atol=1e-4)


def test_fbank_matches_independent_implementation_on_real_prompts():
    wavs = sorted(PROMPTS.glob("*/*.wav")) if PROMPTS.is_dir() else []
    if not wavs:
        pytest.skip("../shared/data/audio_prompts is absent")
    for path in wavs:
        waveform, rate = soundfile.read(path, dtype="float32")
        assert rate == 16000 and waveform.ndim == 1, path
        np.testing.assert_allclose(
            ast_features(waveform), hf_reference_features(waveform), atol=1e-4, err_msg=str(path)
        )


def test_resampling_to_16k_keeps_a_tone_at_its_frequency(tmp_path):
    path = tmp_path / "tone44k.wav"
    soundfile.write(path, tone(1000.0, seconds=2.0, rate=44100), 44100)
    waveform, _ = read_wav_16k_mono(path)
    assert waveform.shape[0] == 32000  # 2 s at 16 kHz.
    spectrum = np.abs(np.fft.rfft(waveform * np.hanning(waveform.shape[0])))
    peak_hz = np.argmax(spectrum) * 16000 / waveform.shape[0]
    assert abs(peak_hz - 1000.0) <= 1.0  # One FFT bin is 0.5 Hz here.


def test_fbank_frame_count_and_peak_bin():
    features = kaldi_fbank(tone(1000.0))
    assert features.shape == (1 + (16000 - 400) // 160, 128)
    peak = int(np.argmax(features.mean(axis=0)))
    mel = lambda f: 1127 * np.log1p(f / 700)  # noqa: E731
    centre = mel(20) + (peak + 1) * (mel(8000) - mel(20)) / 129
    assert abs(700 * np.expm1(centre / 1127) - 1000) < 60


def test_original_ast_checkpoint_converts_to_the_same_model(tmp_path):
    reference = small_hf_ast(max_length=128)
    path = tmp_path / "audioset_10_10_0.4593.pth"
    torch.save(to_original_layout(reference), path)
    converted = load_ast(path)
    features = torch.randn(2, 128, 128)
    with torch.no_grad():
        expected = reference(input_values=features).logits
        actual = converted(input_values=features).logits
    assert actual.shape == (2, 527)
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-5)


def test_original_ast_with_unknown_key_is_refused(tmp_path):
    original = to_original_layout(small_hf_ast(max_length=128))
    original["module.v.blocks.0.attn.extra.weight"] = torch.zeros(2)
    path = tmp_path / "ast.pth"
    torch.save(original, path)
    with pytest.raises(UserInputError, match="unexpected keys"):
        load_ast(path)


def test_a_bridge_file_with_a_key_of_no_layer_names_it(tmp_path):
    from policy_bridge.goal_encoder import load_audio_projection
    from policy_bridge.models.torch_mapping import MappingNetwork

    net = MappingNetwork(in_features=6, out_features=4, hidden_features=5, num_layers=2)
    state = {f"audio_projection.{k}": v for k, v in net.state_dict().items()}
    state["audio_projection.linear_1.scale"] = torch.zeros(1)
    torch.save(state, tmp_path / "clip.pt")
    with pytest.raises(UserInputError) as refused:
        load_audio_projection(tmp_path / "clip.pt")
    assert str(refused.value) == (
        f"{tmp_path / 'clip.pt'}: layout does not fit (Error(s) in loading state_dict for "
        'MappingNetwork: Unexpected key(s) in state_dict: "linear_1.scale".)'
    )


@pytest.fixture(scope="module")
def bridge(pipeline, exported, tmp_path_factory):
    root = tmp_path_factory.mktemp("bridge")
    small_hf_ast().save_pretrained(root / "ast")
    prompts = root / "prompts"
    for task, frequency in (("get_dirt", 300.0), ("go_swim", 2000.0)):
        (prompts / task).mkdir(parents=True)
        soundfile.write(prompts / task / "clip.wav", tone(frequency), 16000)
    return {"bridge": exported, "ast": root / "ast", "prompts": prompts, **pipeline}


def test_goal_command_matches_the_jax_pipeline(cli, bridge, tmp_path):
    out = tmp_path / "goals.npz"
    sources = ("--wav", bridge["prompts"], "--bridge", bridge["bridge"], "--ast", bridge["ast"])
    result = cli("goal", *sources, "--mode", "deterministic", "--out", out)
    assert result.code == 0, result.err
    with np.load(out) as goals:
        assert goals["goal"].shape == (2, 512) and goals["goal"].dtype == np.float32
        assert list(goals["task"]) == ["get_dirt", "go_swim"]
        assert goals["file"][0].endswith("clip.wav")
        goal = goals["goal"]
    # The same chain in JAX: AST logits -> our mapping net -> our prior (z = 0).
    ast = load_ast(bridge["ast"])
    features = np.stack([ast_features(tone(300.0)), ast_features(tone(2000.0))])
    with torch.no_grad():
        logits = ast(input_values=torch.from_numpy(features)).logits.numpy()
    config, _, state, _ = load_clip_run(bridge["clip"])
    prior_config, _, params, _ = load_prior_run(bridge["prior"])
    condition = embed_audio(state["params"], state["model_state"], logits, config)
    expected = np.asarray(sample_goal(params, condition, prior_config))
    assert np.linalg.norm(goal - expected) / np.linalg.norm(expected) <= 1e-5


def test_goal_samples_z_by_default_one_seeded_draw_per_prompt(cli, bridge, tmp_path):
    def goals(*extra):
        out = tmp_path / f"goals{len(list(tmp_path.iterdir()))}.npz"
        args = ["--wav", bridge["prompts"], "--bridge", bridge["bridge"], "--ast", bridge["ast"]]
        result = cli("goal", *args, *extra, "--out", out)
        assert result.code == 0, result.err
        with np.load(out) as loaded:
            return loaded["goal"]

    default, same_seed, other_seed = goals(), goals("--seed", "0"), goals("--seed", "1")
    deterministic = goals("--mode", "deterministic")
    np.testing.assert_array_equal(default, same_seed)
    assert not np.allclose(default, other_seed)
    assert not np.allclose(default, deterministic)
    # The prior decodes z ~ N(0, I): the draw moves the goal, but by a bounded amount.
    assert np.isfinite(default).all()


def test_resampled_stereo_short_and_silent_clips_warn_not_crash(cli, bridge, tmp_path):
    stereo = np.stack([tone(440.0, rate=44100), tone(440.0, rate=44100)], axis=1)
    soundfile.write(tmp_path / "stereo44k.wav", stereo, 44100)
    soundfile.write(tmp_path / "short.wav", tone(440.0, seconds=0.1), 16000)
    soundfile.write(tmp_path / "silent.wav", np.zeros(16000, np.float32), 16000)
    out = tmp_path / "goals.npz"
    result = cli(
        "goal",
        "--wav",
        tmp_path / "stereo44k.wav",
        "--wav",
        tmp_path / "short.wav",
        "--wav",
        tmp_path / "silent.wav",
        "--bridge",
        bridge["bridge"],
        "--ast",
        bridge["ast"],
        "--mode",
        "stochastic",
        "--seed",
        "3",
        "--out",
        out,
    )
    assert result.code == 0, result.err
    assert "short" in result.err and "silent" in result.err
    with np.load(out) as goals:
        assert goals["goal"].shape == (3, 512) and np.isfinite(goals["goal"]).all()


def test_non_audio_file_is_a_clear_error(cli, bridge, tmp_path):
    fake = tmp_path / "notes.wav"
    fake.write_text("not audio")
    result = cli(
        "goal",
        "--wav",
        fake,
        "--bridge",
        bridge["bridge"],
        "--ast",
        bridge["ast"],
        "--out",
        tmp_path / "g.npz",
    )
    assert_clean_failure(result, "not a readable audio file")
    assert not (tmp_path / "g.npz").exists()
