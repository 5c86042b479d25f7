"""A real browser draws the inspect report: where Debian's chromium is installed, a headless
screenshot of a report is taken and must not be blank; elsewhere the test skips."""

import shutil
import subprocess

import cv2
import numpy as np
import pytest

from experiments.synthetic_video import write_video
from tests.test_inspect import report, write_ds, write_goals
from tests.test_inspect_numbers import planted_goals

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium here (Debian: apt-get install chromium)")
def test_a_browser_draws_the_report(cli, tmp_path):
    write_video(tmp_path / "a.mkv", 4.0, seed=1, audio_codec="pcm_s16le")
    ds = write_ds(tmp_path / "ds", [tmp_path / "a.mkv"], [[1.0, 2.0]])
    goals, tasks = planted_goals()
    goals_path = write_goals(tmp_path / "goals.npz", goals, tasks)
    assert report(cli, goals_path, ds, tmp_path / "r", "--top-k", "2").code == 0
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            f"--screenshot={shot}",
            "--window-size=1200,1600",
            (tmp_path / "r" / "index.html").as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (1600, 1200)
    # Not blank: text, the heat map's colours and the strips' frames make many distinct pixels.
    assert image.std() > 20
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 500
