"""``AudioGoalEncoder``: a wav prompt -> a (1, 512) MineCLIP visual goal for STEVE-1.

wav -> 16 kHz mono -> Kaldi fbank (AST features) -> AST logits (527) -> audio mapping net ->
audio-CLIP embedding (512) -> CVAE prior (z = 0, or sampled) -> goal (1, 512) float32.
"""

from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError, command
from policy_bridge.media.audio_io import read_wav_16k_mono
from policy_bridge.models.ast_model import ast_logits, load_ast
from policy_bridge.models.fbank import ast_features, fbank_input_samples
from policy_bridge.models.torch_files import load_state_dict_file


def load_audio_projection(path):
    """The audio mapping net of an exported (or original) AV-CLIP checkpoint, eval mode."""
    from policy_bridge.models.torch_mapping import MappingNetwork

    prefix = "audio_projection."
    state = {
        k[len(prefix) :]: v for k, v in load_state_dict_file(path).items() if k.startswith(prefix)
    }
    if "linear_0.weights" not in state:
        raise UserInputError(f"{path}: no audio_projection keys; not an AV-CLIP checkpoint")
    num_layers = sum(1 for k in state if k.endswith(".weights"))
    module = MappingNetwork(
        in_features=state["linear_0.weights"].shape[1],
        out_features=state[f"linear_{num_layers - 1}.weights"].shape[0],
        hidden_features=state["linear_0.weights"].shape[0],
        num_layers=num_layers,
    )
    _strict_load(module, state, path)
    return module.eval()


def load_prior(path):
    """A CVAE from ``{'state_dict': sd}`` or STEVE-1's bare ``sd``, sizes read off the file."""
    from policy_bridge.models.torch_prior import CVAE

    state = load_state_dict_file(path)
    if "decoder.0.weight" not in state or "encoder.6.weight" not in state:
        raise UserInputError(f"{path}: not a CVAE prior checkpoint (no encoder/decoder keys)")
    latent = state["encoder.6.weight"].shape[0] // 2
    module = CVAE(
        input_dim=state["decoder.6.weight"].shape[0],
        condition_dim=state["decoder.0.weight"].shape[1] - latent,
        hidden_dim=state["decoder.0.weight"].shape[0],
        latent_dim=latent,
    )
    _strict_load(module, state, path)
    return module.eval()


def _strict_load(module, state, path) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as error:
        # torch's first line only names the module; the keys and shapes follow on the next.
        detail = " ".join(str(error).split())
        raise UserInputError(f"{path}: layout does not fit ({detail})") from None


class AudioGoalEncoder:
    """Turns audio prompts into STEVE-1 goals with exported bridge files and an AST model.

    Args:
        bridge_dir: a directory written by ``steve-audio export`` (avclip.pth, audio_prior.pth).
        ast: an HF-format AST directory or the original ``audioset_10_10_0.4593.pth``.
        mode: ``stochastic`` (one z ~ N(0, I) per prompt, as the originals; the default) or
            ``deterministic`` (z = 0: the same goal on every run).
        seed: seeds the stochastic draws.
    """

    def __init__(self, bridge_dir, ast, mode: str = "stochastic", seed: int = 0):
        import torch

        bridge_dir = Path(bridge_dir)
        for name in ("avclip.pth", "audio_prior.pth"):
            if not (bridge_dir / name).is_file():
                raise UserInputError(
                    f"{bridge_dir}: no {name}; write it with `{command('export')}`"
                )
        self.projection = load_audio_projection(bridge_dir / "avclip.pth")
        self.prior = load_prior(bridge_dir / "audio_prior.pth")
        self.ast = load_ast(ast)
        self.num_frames = int(self.ast.config.max_length)
        self.input_samples = fbank_input_samples(self.num_frames)
        self.mode = mode
        self.generator = torch.Generator().manual_seed(seed)

    def logits(self, waveform: np.ndarray) -> np.ndarray:
        """(samples,) 16 kHz -> (1, 527) AST logits."""
        return ast_logits(self.ast, ast_features(waveform, self.num_frames)[None])

    def embed(self, waveform: np.ndarray) -> np.ndarray:
        """(samples,) 16 kHz mono -> (1, 512) float32 audio-CLIP embedding: the prior's
        condition."""
        import torch

        with torch.no_grad():
            return self.projection(torch.from_numpy(self.logits(waveform))).numpy()

    def encode_waveform(self, waveform: np.ndarray) -> np.ndarray:
        """(samples,) 16 kHz mono -> (1, 512) float32 goal."""
        import torch

        with torch.no_grad():
            condition = torch.from_numpy(self.embed(waveform))
            if self.mode == "deterministic":
                z = torch.zeros(1, self.prior.latent_dim)
            else:
                z = torch.randn(1, self.prior.latent_dim, generator=self.generator)
            goal = self.prior.decode(z, condition)
        return goal.numpy().astype(np.float32)

    def encode_file(self, path) -> tuple[np.ndarray, list[str]]:
        """A wav file -> ((1, 512) goal, warnings about the clip). Only the first
        ``input_samples`` (10.24 s for the AudioSet AST) are read: AST sees no more."""
        waveform, warnings = read_wav_16k_mono(path, max_samples=self.input_samples)
        goal = self.encode_waveform(waveform)
        if not np.isfinite(goal).all():
            raise UserInputError(f"{path}: the goal came out non-finite; nothing was written")
        return goal, warnings


def video_goal(mineclip, path) -> tuple[np.ndarray, list[str]]:
    """A video clip -> ((1, 512) MineCLIP embedding of its first second, warnings): the 16
    frames a dataset window would take from the 32 fps timeline, counted from the clip's first
    frame, as a visual prompt."""
    import torch

    from policy_bridge.media.timeline import MediaError
    from policy_bridge.media.video import probe_video, timeline_frames
    from policy_bridge.media.windows import FRAMES_PER_WINDOW, WINDOW_SECONDS, window_ticks

    ticks = window_ticks(np.zeros(1), "floor")[0].tolist()
    try:
        track = probe_video(path)
        first_frame = track.origin_s + track.span.start_s
        frames = [frame for _, frame in timeline_frames(path, ticks, origin_s=first_frame)]
    except MediaError as error:
        raise UserInputError(f"{path}: {error}") from None
    warnings = []
    seconds = track.span.end_s - track.span.start_s
    if seconds < WINDOW_SECONDS:
        warnings.append(
            f"{path}: only {seconds:.2f} s long; its last frame fills the rest of the "
            f"{FRAMES_PER_WINDOW} frames"
        )
    with torch.inference_mode():
        goal = mineclip.encode_video(torch.from_numpy(np.stack(frames))[None]).numpy()
    return goal.astype(np.float32), warnings
