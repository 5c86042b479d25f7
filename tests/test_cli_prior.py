import json

import numpy as np
import torch

from jaxclip.clip.run import load_clip_run
from policy_bridge.export import clip_key_table, to_torch_state_dict
from policy_bridge.models.torch_mapping import AudioVideoProjections
from tests.conftest import SMALL_PRIOR, assert_clean_failure

PRIOR_KEYS = {
    "mse",
    "cosine_mean",
    "cosine_median",
    "r1",
    "r5",
    "r10",
    "baseline_mse",
    "baseline_cosine_mean",
    "baseline_r1",
    "baseline_r5",
    "baseline_r10",
    "task_accuracy",
    "n",
}


def test_prior_data_has_the_original_format_and_carries_extra_keys(pipeline):
    with np.load(pipeline["val"]) as data:
        assert data["audio"].shape == (256, 512) and data["video"].shape == (256, 512)
        assert data["task"].shape == (256,)


def test_prior_data_writes_the_eval_mode_audio_embeddings(cli, pipeline, synthetic_files, tmp_path):
    out = tmp_path / "embedded.npz"
    args = ["--run", pipeline["clip"], "--data", synthetic_files["val"], "--out", out]
    assert cli("embed", *args).code == 0
    with np.load(out) as embedded, np.load(pipeline["val"]) as prior_data:
        np.testing.assert_array_equal(prior_data["audio"], embedded["audio"])
        audio = prior_data["audio"]
    # Independently: torch's own BatchNorm1d in eval mode, through the exported weights.
    config, _, state, _ = load_clip_run(pipeline["clip"])
    module = AudioVideoProjections(
        hidden=config.audio.hidden_dim, num_layers=config.audio.num_layers
    )
    table = clip_key_table(state["params"], state["model_state"])
    module.load_state_dict(to_torch_state_dict(table), strict=True)
    with np.load(synthetic_files["val"]) as raw, torch.no_grad():
        expected = module.eval().audio_projection(torch.from_numpy(raw["audio"])).numpy()
        train_mode = module.train().audio_projection(torch.from_numpy(raw["audio"])).numpy()
    np.testing.assert_allclose(audio, expected, rtol=1e-4, atol=1e-5)
    assert not np.allclose(audio, train_mode, rtol=1e-4, atol=1e-5)


def test_eval_prior_prints_every_key(cli, pipeline):
    result = cli("eval-prior", "--run", pipeline["prior"], "--data", pipeline["val"])
    assert result.code == 0, result.err
    metrics = json.loads(result.out)
    assert PRIOR_KEYS <= metrics.keys()
    assert metrics["n"] == 256 and 0 <= metrics["task_accuracy"] <= 1
    drawn = ("--mode", "stochastic", "--samples", "3")
    result = cli("eval-prior", "--run", pipeline["prior"], "--data", pipeline["val"], *drawn)
    stochastic = json.loads(result.out)
    assert stochastic["mode"] == "stochastic" and stochastic["mse"] != metrics["mse"]


def test_task_accuracy_is_null_without_task_key(cli, pipeline, write_npz):
    with np.load(pipeline["val"]) as data:
        bare = write_npz("bare.npz", audio=data["audio"], video=data["video"])
    metrics = json.loads(cli("eval-prior", "--run", pipeline["prior"], "--data", bare).out)
    assert metrics["task_accuracy"] is None


def test_predict_goal_writes_float32_goals(cli, pipeline, tmp_path):
    out = tmp_path / "g.npz"
    options = ("--mode", "stochastic", "--samples", "2", "--seed", "4", "--out", out)
    result = cli("predict-goal", "--run", pipeline["prior"], "--data", pipeline["val"], *options)
    assert result.code == 0, result.err
    with np.load(out) as goals:
        assert goals["goal"].shape == (256, 512) and goals["goal"].dtype == np.float32


def test_prior_metrics_log_and_best_checkpoint(pipeline):
    records = [
        json.loads(x) for x in (pipeline["prior"] / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["epoch"] for r in records] == [1, 2, 3] and "val_loss" in records[0]
    assert (pipeline["prior"] / "checkpoints" / "best.npz").is_file()


def test_ast_logits_are_refused_with_a_hint(cli, synthetic_files, tmp_path):
    result = cli(
        "train-prior", "--train", synthetic_files["train"], "--out", tmp_path / "p", *SMALL_PRIOR
    )
    assert_clean_failure(result, "expected (N, 512)", "not 527-d AST logits")
    assert not (tmp_path / "p").exists()


def test_unfinished_clip_run_is_refused(cli, synthetic_files, tmp_path, pipeline):
    import shutil

    unfinished = tmp_path / "clip"
    shutil.copytree(pipeline["clip"], unfinished)
    record = json.loads((unfinished / "run.json").read_text())
    (unfinished / "run.json").write_text(json.dumps({**record, "finished": False}))
    result = cli(
        "prior-data",
        "--clip",
        unfinished,
        "--data",
        synthetic_files["val"],
        "--out",
        tmp_path / "p.npz",
    )
    assert_clean_failure(result, "has not finished")
    result = cli(
        "prior-data",
        "--clip",
        pipeline["prior"],
        "--data",
        synthetic_files["val"],
        "--out",
        tmp_path / "p.npz",
    )
    assert_clean_failure(result, "expected a 'clip' run")
    assert not (tmp_path / "p.npz").exists()


def test_nan_rows_and_negative_beta(cli, pipeline, write_npz, tmp_path):
    with np.load(pipeline["train"]) as data:
        audio = data["audio"].copy()
        audio[:4, 0] = np.nan
        nan_file = write_npz("nan.npz", audio=audio, video=data["video"])
    result = cli("train-prior", "--train", nan_file, "--out", tmp_path / "p", *SMALL_PRIOR)
    assert_clean_failure(result, "4 of 512 rows")
    result = cli(
        "train-prior",
        "--train",
        pipeline["train"],
        "--out",
        tmp_path / "p",
        "--beta",
        "-1",
        *SMALL_PRIOR,
    )
    assert_clean_failure(result, "--beta", "must be >= 0")
    assert not (tmp_path / "p").exists()
