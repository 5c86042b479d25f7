"""A real browser reads the inspect report: Debian's chromium, driven by Playwright, opens
the index and every goal's page from disk and checks what a reader would see. Every image
has loaded (``naturalWidth > 0``) and is visible once scrolled to, every clip and prompt has
loaded its media (``readyState``), every link resolves, and each goal page shows as many
strips as the summary says. A broken image, a hidden strip and a dead link, planted, each
fail the check. Skips where chromium or Playwright is missing (``.ci/run`` installs both)."""

import json
import shutil
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from tests.test_inspect import write_ds, write_goals
from tests.test_inspect_numbers import basis

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
playwright = pytest.importorskip("playwright.sync_api", reason="no Playwright (pip install)")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium here (Debian: apt-get install chromium)"
)

MEDIA_WAIT_MS = 10_000

# Runs in the page: what a reader would miss, element by element.
CHECK_SCRIPT = """
async () => {
  const problems = [];
  for (const image of document.querySelectorAll('img')) {
    image.scrollIntoView();
    await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
    if (!image.complete || image.naturalWidth === 0)
      problems.push('image did not load: ' + image.getAttribute('src'));
    const box = image.getBoundingClientRect();
    if (!image.checkVisibility({checkOpacity: true, checkVisibilityCSS: true})
        || box.width < 2 || box.height < 2)
      problems.push('image not visible: ' + image.getAttribute('src'));
  }
  for (const media of document.querySelectorAll('audio, video')) {
    if (media.readyState < 1 || media.error)
      problems.push('media did not load: ' + media.getAttribute('src'));
  }
  return problems;
}
"""


def page_problems(page, path: Path) -> list[str]:
    """Everything wrong with the page at ``path`` as the browser shows it."""
    page.goto(path.as_uri())
    page.wait_for_load_state("load")
    media = page.locator("audio, video")
    for index in range(media.count()):
        try:
            media.nth(index).evaluate(
                "m => m.readyState >= 1 || new Promise((ok, fail) => {"
                "m.addEventListener('loadedmetadata', ok); m.addEventListener('error', ok);"
                "m.load(); })",
                timeout=MEDIA_WAIT_MS,
            )
        except playwright.Error:
            pass  # Reported by the check below.
    problems = page.evaluate(CHECK_SCRIPT)
    for href in page.eval_on_selector_all("a", "links => links.map(a => a.href)"):
        target = Path(unquote(urlparse(href).path))
        if urlparse(href).scheme == "file" and not target.exists():
            problems.append(f"dead link: {href}")
    return problems


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as driver:
        launched = driver.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield launched
        launched.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    yield context.new_page()
    context.close()


@pytest.fixture
def written_report(tmp_path, cli):
    root = tmp_path / "made"
    videos = [root / "v" / "dig" / "clip1.mkv", root / "v" / "swim" / "clip1.mkv"]
    for seed, video in enumerate(videos):
        video.parent.mkdir(parents=True)
        write_video(video, 4.0, seed=seed, audio_codec="pcm_s16le")
    ds = write_ds(root / "ds", videos, [[0.5, 1.75], [1.0, 2.5]])
    import soundfile

    wav = root / "prompts" / "dig" / "knock.wav"
    wav.parent.mkdir(parents=True)
    soundfile.write(wav, 0.1 * np.sin(np.arange(8000) / 9.0).astype(np.float32), 16000)
    goals = write_goals(
        root / "goals.npz",
        [basis(1, 0.5), basis(0, 0, 1, 0.5), basis(0, 1, 0, 0, 0.1)],
        ["dig", "swim", "dig"],
        [str(wav), "", ""],
    )
    result = cli("inspect", "--goals", goals, "--data", ds, "--out", root / "r",
                        "--top-k", "2")  # fmt: skip
    assert result.code == 0, result.err
    return root / "r"


def pages_of(folder: Path) -> list[Path]:
    return [folder / "index.html", folder / "by_margin.html", *sorted(folder.glob("goals/*.html"))]


def test_every_page_shows_what_it_names(written_report, page):
    summary = json.loads((written_report / "summary.json").read_text())
    for path in pages_of(written_report):
        assert page_problems(page, path) == [], path
    for number, goal in enumerate(summary["goals"]):
        page.goto((written_report / "goals" / f"goal{number}.html").as_uri())
        strips = sum(1 for n in goal["neighbours"] if n["strip"])
        assert strips == len(goal["neighbours"]) == 2
        assert page.locator("img.strip").count() == strips
        assert page.locator("video.clip").count() == strips
    page.goto((written_report / "goals" / "goal0.html").as_uri())
    assert page.locator("audio").count() == 1  # Goal 0's prompt.
    # The index fits the viewport's width: no horizontal scrolling.
    page.goto((written_report / "index.html").as_uri())
    assert page.evaluate("document.documentElement.scrollWidth") <= 1280


def test_planted_faults_fail_the_check(written_report, page, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(written_report, broken)
    summary = json.loads((broken / "summary.json").read_text())
    strip = summary["goals"][0]["neighbours"][0]["strip"]
    (broken / strip).unlink()
    assert f"image did not load: ../{strip}" in page_problems(page, broken / "goals" / "goal0.html")
    clip = summary["goals"][1]["neighbours"][0]["clip"]
    (broken / clip).write_bytes(b"not a clip")
    assert f"media did not load: ../{clip}" in page_problems(page, broken / "goals" / "goal1.html")
    (broken / "goals" / "goal2.html").unlink()
    assert any("dead link" in p for p in page_problems(page, broken / "index.html"))
    # A strip hidden by the page's own style.
    hidden = written_report.parent / "hidden"
    shutil.copytree(written_report, hidden, dirs_exist_ok=True)
    goal_page = hidden / "goals" / "goal2.html"
    goal_page.write_text(
        goal_page.read_text().replace("</style>", "img.strip { visibility: hidden; }</style>")
    )
    problems = page_problems(page, goal_page)
    assert sum("image not visible" in p for p in problems) == 2


def test_thirty_goals_read_without_scrolling_sideways(cli, page, tmp_path):
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(300, 512)).astype(np.float32)
    tasks = [f"a_rather_long_task_name_{n % 12}" for n in range(300)]
    np.savez(tmp_path / "rows.npz", video=rows, task=np.array(tasks))
    goal_tasks = [tasks[n] for n in range(30)]
    files = [f"/prompts/{t}/prompt_with_a_long_name_{n}.wav" for n, t in enumerate(goal_tasks)]
    goals = write_goals(tmp_path / "goals.npz", rows[:30] + 0.1, goal_tasks, files)
    result = cli("inspect", "--goals", goals, "--data", tmp_path / "rows.npz", "--out",
                 tmp_path / "r")  # fmt: skip
    assert result.code == 0, result.err
    for path in pages_of(tmp_path / "r"):
        assert page_problems(page, path) == [], path
        assert page.evaluate("document.documentElement.scrollWidth") <= 1280, path
    page.goto((tmp_path / "r" / "index.html").as_uri())
    assert page.locator("table.heat td").count() == 900
    assert page.locator("table.heat td").first.get_attribute("title").endswith(": 1.0000")
