"""The report's ``index.html``, from its summary: plain HTML and CSS, no script, its images
named relative to it, every value escaped."""

from html import escape
from pathlib import Path

STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1180px;
       color: #222; background: #fff; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0; }
td, th { padding: 3px 8px; border-bottom: 1px solid #e4e4e4; text-align: left;
         vertical-align: middle; font-size: 0.9em; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
img.strip { width: 540px; display: block; }
.problem { color: #a40000; font-style: italic; }
.goal { margin-bottom: 2.2em; }
.note { color: #555; font-size: 0.9em; }
nav a { margin-right: 0.8em; }
"""


def _image(src: str, alt: str, css: str = "") -> str:
    extra = f' class="{css}"' if css else ""
    return f'<img src="{escape(src)}" alt="{escape(alt)}"{extra}>'


def _header(summary: dict) -> list[str]:
    goals = summary["goals"]
    return [
        "<h1>What the goals ask for</h1>",
        f'<p class="note">{len(goals)} goals from <code>{escape(str(summary.get("goals_file")))}'
        f"</code> against {summary['rows']:,} windows of "
        f"<code>{escape(str(summary.get('data')))}</code> ({summary['dim']}-d), top "
        f"{summary['top_k']} by cosine. steve-audio {escape(summary['version'])}.</p>",
        "<nav>"
        + "".join(f'<a href="#goal{n}">{escape(g["label"])}</a>' for n, g in enumerate(goals))
        + "</nav>",
    ]


def _between_prompts(summary: dict) -> list[str]:
    parts = [
        "<h2>Between prompts</h2>",
        '<p class="note">Goals that are close here ask the policy for the same thing, '
        "whatever their prompts sounded like.</p>",
        _image("goal_cosines.png", "cosines between the goals"),
    ]
    confusion = summary["task_confusion"]
    if confusion is None:
        parts.append('<p class="note">All goals carry one task: no task-level comparison.</p>')
        return parts
    parts += [
        "<h3>Tasks whose goals sit nearer another task's</h3>",
        '<p class="note">For each task, the share of its goals whose nearest other goal '
        "belongs to another task.</p>",
        "<table><tr><th>task</th><th>goals</th><th>nearest goal elsewhere</th><th>share</th>"
        "<th>mostly</th></tr>",
    ]
    for entry in confusion:
        parts.append(
            f'<tr><td>{escape(entry["task"])}</td><td class="num">{entry["goals"]}</td>'
            f'<td class="num">{entry["confused"]}</td>'
            f'<td class="num">{100 * entry["share"]:.0f} %</td>'
            f"<td>{escape(entry['confused_with'] or '')}</td></tr>"
        )
    parts.append("</table>")
    return parts


def _map(summary: dict) -> list[str]:
    drawn = summary["map"]["rows_drawn"]
    return [
        "<h2>Map</h2>",
        f'<p class="note">The dataset\'s video rows in 2-D (PCA of unit rows, fitted on '
        f"{drawn:,} of them), the goals placed on it.</p>",
        _image("map.png", "map of the dataset windows and the goals"),
    ]


def _goal(number: int, goal: dict) -> list[str]:
    parts = [
        f'<div class="goal" id="goal{number}"><h2>{escape(goal["label"])}</h2>',
        f'<p class="note">{escape(goal["modality"])} prompt <code>{escape(goal["file"])}</code>, '
        f"task {escape(goal['task'])}</p>",
        _image(goal["histogram_image"], f"cosines of {goal['label']}"),
        "<table><tr><th>#</th><th>frames</th><th>video</th><th>time</th><th>cosine</th>"
        "<th>row's task</th></tr>",
    ]
    for rank, neighbour in enumerate(goal["neighbours"], start=1):
        if neighbour.get("strip"):
            picture = _image(neighbour["strip"], f"window {neighbour['row']}", "strip")
        else:
            picture = f'<span class="problem">{escape(neighbour.get("strip_problem") or "")}</span>'
        video = neighbour["video"]
        shown = escape(Path(video).name) if video else "-"
        title = escape(video or "")
        start = neighbour["start_s"]
        time = "-" if start is None else f"{start:.2f} s"
        parts.append(
            f'<tr><td class="num">{rank}</td><td>{picture}</td>'
            f'<td title="{title}">{shown}</td><td class="num">{time}</td>'
            f'<td class="num">{neighbour["cosine"]:.3f}</td>'
            f"<td>{escape(neighbour['task'] or '')}</td></tr>"
        )
    parts.append("</table></div>")
    return parts


def render_page(summary: dict) -> str:
    body = _header(summary) + _between_prompts(summary) + _map(summary)
    for number, goal in enumerate(summary["goals"]):
        body += _goal(number, goal)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        "<title>steve-audio inspect</title>"
        f"<style>{STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
    )
