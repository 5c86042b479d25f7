"""Torch trainers of the same recipes: the peers every bench measures the JAX trainers against.

Written as a torch user would write them (and as the original scripts did), so a ratio
against them says what switching to this project gains."""

import contextlib
import time


def torch_description() -> str:
    import torch

    return f"torch {torch.__version__} ({torch.get_num_threads()} threads)"


def torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def torch_gpu_name() -> str:
    """The CUDA GPU torch sees, or "none"."""
    import torch

    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"


def torch_product(dtype: str, size: int, device: str = "cpu"):
    """A function that runs one ``torch.mm`` of ``size``² operands of ``dtype`` ("bf16" or
    "float32") on ``device`` and returns once it is done: what the benches time as torch's
    product rate."""
    import torch

    kind = torch.bfloat16 if dtype == "bf16" else torch.float32
    x = torch.randn(size, size, generator=torch.Generator().manual_seed(0)).to(device, kind)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def run() -> None:
        torch.mm(x, x)
        sync()

    return run


def torch_sees_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def torch_clip_trainer(data_np, batch_size, steps, seed, autocast: bool, device: str = "cpu"):
    """The faithful torch loop; ``autocast`` runs it under ``torch.autocast(device, bf16)``,
    what a torch user who wants speed would do (on CPUs with AMX it reaches AMX). Returns a
    function that trains ``steps`` batches and returns their samples/s."""
    import torch

    from policy_bridge.models.torch_mapping import AudioVideoProjections

    torch.manual_seed(seed)
    model = AudioVideoProjections().to(device).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    audio = torch.from_numpy(data_np["audio"]).to(device)
    video = torch.from_numpy(data_np["video"]).to(device)
    precision = (
        torch.autocast(device, dtype=torch.bfloat16) if autocast else contextlib.nullcontext()
    )
    synchronize = torch.cuda.synchronize if device == "cuda" else lambda: None

    def one_round() -> float:
        order = torch.randperm(audio.shape[0], device=device)
        synchronize()
        started = time.perf_counter()
        for step in range(steps):
            rows = order[step * batch_size : (step + 1) * batch_size]
            optimizer.zero_grad(set_to_none=True)
            with precision:
                loss = model(audio[rows], video[rows])
            loss.backward()
            optimizer.step()  # Once: the original's second step() per batch is a bug.
        synchronize()
        return steps * batch_size / (time.perf_counter() - started)

    return one_round


def torch_prior_epoch(data, batch_size, num_workers, device: str = "cpu"):
    """One epoch of the original train_audio_prior.py's loop: a shuffling DataLoader with
    ``num_workers`` workers, the CVAE, KL (summed) plus MSE, AdamW at 1e-4; returns a function
    that trains one epoch and returns its seconds. On ``device`` "cuda" each batch is moved
    to the GPU as the original's ``.to(device)`` does."""
    import torch
    import torch.nn.functional as F
    from torch.utils.data import DataLoader, TensorDataset

    from policy_bridge.models.torch_prior import CVAE

    torch.manual_seed(0)
    model = CVAE().to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    dataset = TensorDataset(torch.from_numpy(data["audio"]), torch.from_numpy(data["video"]))
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=num_workers)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def one_epoch() -> float:
        started = time.perf_counter()
        for audio, video in loader:
            audio, video = audio.to(device), video.to(device)
            reconstruction, mu, logvar = model(video, audio)
            kl = -0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp())
            loss = kl + F.mse_loss(reconstruction, video)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        sync()
        return time.perf_counter() - started

    return one_epoch
