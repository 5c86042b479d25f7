"""The report's pages, from its summary: plain HTML and CSS, no script, every file named
relative to the page, every value escaped.

``index.html`` lists the goals (by task; ``by_margin.html`` the same list by margin, least
certain first) with what each reaches, the goals that collapse into one, the tasks' table,
the goals' cosines as a table of coloured cells and the map. Each goal has a page of its own
(``goals/goalN.html``): its prompt's audio, its cosine histogram and its nearest windows,
each a strip of frames (a link to the full-size image) and a clip to play.
"""

from html import escape

from policy_bridge.inspect.histogram_svg import histogram_svg

STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1180px;
       padding: 0 12px; color: #222; background: #fff; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0; }
td, th { padding: 3px 8px; border-bottom: 1px solid #e4e4e4; text-align: left;
         vertical-align: middle; font-size: 0.9em; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
img.strip { width: 540px; max-width: 100%; display: block; }
video.clip { width: 192px; display: block; }
img.map { max-width: 100%; }
.problem { color: #a40000; font-style: italic; }
.warning { color: #7a4b00; background: #fff6e0; padding: 6px 10px; border-left: 4px solid #e0a000; }
.flag { color: #a40000; font-weight: bold; }
.note { color: #555; font-size: 0.9em; }
.path { font-family: ui-monospace, monospace; font-size: 0.85em; overflow-wrap: anywhere; }
nav.goals { display: flex; flex-wrap: wrap; gap: 4px 12px; }
table.goals { width: 100%; table-layout: fixed; }
table.goals td, table.goals th { overflow-wrap: anywhere; }
table.goals th:first-child { width: 2.5em; }
table.goals th:nth-child(2) { width: 22%; }
table.heat { border-collapse: collapse; table-layout: fixed; }
table.heat td, table.heat th { padding: 0; border: none; text-align: center; font-size: 9px; }
table.heat th.row { text-align: right; padding-right: 4px; white-space: nowrap; }
"""

TOOL = "steve-audio"  # The pages' titles and footers name the tool that wrote them.
SHORT_HEAT = 24  # Up to this many goals, every heat-map cell shows its value.
HEAT_WIDTH = 900  # Pixels the heat map's cells share, so it fits the page at any count.


def _page(title: str, body: list[str]) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )


def _warnings(summary: dict) -> list[str]:
    lines = list(summary["warnings"])
    count, listed = summary["zero_row_count"], summary["zero_rows"]
    if count:
        more = ", …" if count > len(listed) else ""
        lines.append(
            f"{count} rows are all zeros (rows {', '.join(map(str, listed))}{more}): they have "
            "no direction, so their cosine to every goal is 0"
        )
    return [f'<p class="warning">{escape(line)}</p>' for line in lines]


def _percent(share) -> str:
    return "-" if share is None else f"{100 * share:.0f} %"


def _collapsed(summary: dict) -> list[str]:
    groups = summary["collapsed"]
    if not groups:
        return []
    parts = [
        "<h2>Goals that collapse into one</h2>",
        f'<p class="note">These goals have cosines of {summary["collapse_cosine"]} or more '
        "with each other (through a chain of such pairs): the policy is asked for the same "
        "thing by each of them, whatever their prompts meant. Goals of different tasks in one "
        "group cannot tell those tasks apart. Goals collapse when the encoders do not tell the "
        "prompts apart: random-init weights do, and so do prompts that the AST hears alike."
        "</p><ul>",
    ]
    for group in groups:
        names = ", ".join(
            f'<a href="goals/goal{n}.html">{escape(label)}</a>'
            for n, label in zip(group["goals"], group["labels"], strict=True)
        )
        parts.append(
            f"<li>{len(group['goals'])} goals, {len(group['tasks'])} tasks, lowest cosine "
            f"{group['min_cosine']:.4f}: {names}</li>"
        )
    parts.append("</ul>")
    return parts


def _task_table(summary: dict) -> list[str]:
    if summary["task_reach"] is None:
        return [
            "<h2>Tasks</h2>",
            '<p class="note">The rows carry no <code>task</code>: which tasks the goals reach '
            "is not known (build the DS/ with tasks from the video folders).</p>",
        ]
    parts = [
        "<h2>Tasks</h2>",
        f'<p class="note">For the goals of each task: the share of their shown windows '
        f"that are of their own task (the rows' own <code>task</code>), and how many goals "
        f"have under {_percent(summary['own_task_share'])} of theirs there.</p>",
        "<table><tr><th>task</th><th>goals</th><th>windows of its own task</th>"
        "<th>goals flagged</th></tr>",
    ]
    for entry in summary["task_reach"]:
        own = entry["own_share"]
        shown = "not a task of any row" if own is None else _percent(own)
        parts.append(
            f'<tr><td>{escape(entry["task"])}</td><td class="num">{entry["goals"]}</td>'
            f'<td class="num">{shown}</td><td class="num">{entry["flagged"]}</td></tr>'
        )
    parts.append("</table>")
    return parts


def _group_of(summary: dict) -> dict[int, int]:
    return {n: g for g, group in enumerate(summary["collapsed"], 1) for n in group["goals"]}


def _goal_table(summary: dict, order: list[int], sorted_by: str) -> list[str]:
    other = ("by_margin.html", "margin") if sorted_by == "task" else ("index.html", "task")
    parts = [
        "<h2>Goals</h2>",
        f'<p class="note">Sorted by {sorted_by}; <a href="{other[0]}">sort by {other[1]}</a>. '
        f"Top task: the task most of a goal's {summary['top_k']} shown windows belong to; "
        "margin: its share less the next task's.</p>",
        '<table class="goals"><tr><th>#</th><th>goal</th><th>task</th><th>modality</th>'
        "<th>top task</th>"
        "<th>share</th><th>margin</th><th>own task</th><th>top 1 %</th><th>group</th>"
        "<th></th></tr>",
    ]
    groups = _group_of(summary)
    for number in order:
        goal = summary["goals"][number]
        reach = goal.get("reach")
        cells = ["-"] * 5
        flag = ""
        if reach:
            wide = next(iter(reach["top_share_shares"].items()))
            cells = [
                escape(reach["top_task"]),
                _percent(reach["top_k_shares"][reach["top_task"]]),
                f"{reach['margin']:.2f}",
                _percent(reach["own_task_share"]),
                f"{escape(wide[0])} {_percent(wide[1])}",
            ]
            flag = '<span class="flag">mostly another task</span>' if reach["flagged"] else ""
        group = groups.get(number)
        parts.append(
            f'<tr><td class="num">{number}</td>'
            f'<td><a href="goals/goal{number}.html">{escape(goal["label"])}</a></td>'
            f"<td>{escape(goal['task'])}</td><td>{escape(goal['modality'])}</td>"
            f'<td>{cells[0]}</td><td class="num">{cells[1]}</td>'
            f'<td class="num">{cells[2]}</td><td class="num">{cells[3]}</td><td>{cells[4]}</td>'
            f'<td class="num">{"" if group is None else group}</td><td>{flag}</td></tr>'
        )
    parts.append("</table>")
    return parts


def heat_colour(cosine: float) -> str:
    """Blue (-1) through white (0) to red (1), as CSS."""
    level = max(-1.0, min(1.0, cosine))
    fade = round(255 * (1 - abs(level)))
    return f"rgb(255,{fade},{fade})" if level >= 0 else f"rgb({fade},{fade},255)"


def _heat_map(summary: dict) -> list[str]:
    goals, cosines = summary["goals"], summary["goal_cosines"]
    count = len(goals)
    cell = max(4, min(36, HEAT_WIDTH // max(count, 1)))
    rows = []
    for i, line in enumerate(cosines):
        cells = []
        for j, value in enumerate(line):
            title = f"{goals[i]['label']} · {goals[j]['label']}: {value:.4f}"
            text = f"{value:.2f}" if count <= SHORT_HEAT else ""
            ink = "#fff" if abs(value) > 0.6 else "#000"
            cells.append(
                f'<td title="{escape(title)}" style="background:{heat_colour(value)};'
                f'color:{ink};width:{cell}px;height:{cell}px">{text}</td>'
            )
        rows.append(f'<tr><th class="row">{i}</th>{"".join(cells)}</tr>')
    return [
        "<h2>Between goals</h2>",
        '<p class="note">Cosines between the goals, goal numbers as in the table above '
        "(hover a cell for its goals and value); red is alike, blue opposite.</p>",
        f'<table class="heat">{"".join(rows)}</table>',
    ]


def _map(summary: dict) -> list[str]:
    drawn = summary["map"]["rows_drawn"]
    return [
        "<h2>Map</h2>",
        f'<p class="note">The dataset\'s video rows in 2-D (PCA of unit rows, fitted on '
        f"{drawn:,} of them), coloured by task where the rows have one; each goal a star "
        "labelled with its number.</p>",
        '<img class="map" src="map.png" alt="map of the dataset windows and the goals">',
    ]


def _header(summary: dict) -> list[str]:
    goals = summary["goals"]
    shown = (
        "one window a moment (windows of one video less than a window apart count as one, "
        "the nearest kept)"
        if summary["shown"] == "moments"
        else "the plain ranking"
    )
    return [
        "<h1>What the goals ask for</h1>",
        f'<p class="note">{len(goals)} goals from <code>{escape(str(summary.get("goals_file")))}'
        f"</code> against {summary['rows']:,} windows of "
        f"<code>{escape(str(summary.get('data')))}</code> ({summary['dim']}-d): each goal's "
        f"top {summary['top_k']} by cosine, {shown}. {TOOL} "
        f"{escape(summary['version'])}.</p>",
    ]


def _index(summary: dict, order: list[int], sorted_by: str) -> str:
    goals = summary["goals"]
    links = "".join(
        f'<a href="goals/goal{n}.html">{escape(g["label"])}</a>' for n, g in enumerate(goals)
    )
    body = (
        _header(summary)
        + _warnings(summary)
        + [f'<nav class="goals">{links}</nav>']
        + _collapsed(summary)
        + _task_table(summary)
        + _goal_table(summary, order, sorted_by)
        + _heat_map(summary)
        + _map(summary)
    )
    return _page(f"{TOOL} inspect", body)


def _shares(shares: dict) -> str:
    return ", ".join(f"{escape(task)} {_percent(share)}" for task, share in shares.items())


def _goal_page(summary: dict, number: int) -> str:
    goal = summary["goals"][number]
    parts = [
        '<p><a href="../index.html">all goals</a></p>',
        f"<h1>{escape(goal['label'])}</h1>",
        f'<p class="note">{escape(goal["modality"])} goal, task {escape(goal["task"])}, from '
        f"<code>{escape(goal['file'] or '-')}</code></p>",
    ]
    if goal.get("prompt_audio"):
        parts.append(
            f'<p>The prompt: <audio controls preload="metadata" '
            f'src="../{escape(goal["prompt_audio"])}"></audio></p>'
        )
    reach = goal.get("reach")
    if reach:
        flag = ' <span class="flag">mostly another task</span>' if reach["flagged"] else ""
        parts.append(
            f"<p>Its {len(goal['neighbours'])} windows: {_shares(reach['top_k_shares'])}; "
            f"its top 1 % ({summary['top_share_rows']:,} rows): "
            f"{_shares(reach['top_share_shares'])}. Top task {escape(reach['top_task'])}, "
            f"margin {reach['margin']:.2f}.{flag}</p>"
        )
    parts.append(
        histogram_svg(goal["histogram"], [n["cosine"] for n in goal["neighbours"]], goal["label"])
    )
    parts += [
        "<table><tr><th>#</th><th>frames</th><th>clip</th><th>video</th><th>episode</th>"
        "<th>row</th><th>time</th><th>cosine</th><th>row's task</th></tr>"
    ]
    for rank, neighbour in enumerate(goal["neighbours"], start=1):
        parts.append(_neighbour_row(rank, neighbour))
    parts.append("</table>")
    return _page(f"{TOOL} inspect: {goal['label']}", parts)


def _neighbour_row(rank: int, neighbour: dict) -> str:
    if neighbour.get("strip"):
        strip = escape(neighbour["strip"])
        picture = (
            f'<a href="../{strip}"><img class="strip" src="../{strip}" '
            f'alt="window {neighbour["row"]}"></a>'
        )
    else:
        picture = f'<span class="problem">{escape(neighbour["strip_problem"])}</span>'
    clip = ""
    if neighbour.get("clip"):
        clip = (
            f'<video class="clip" controls preload="metadata" '
            f'src="../{escape(neighbour["clip"])}"></video>'
        )
    video = neighbour.get("video_shown")
    shown = "-" if video is None else escape(video)
    if video is not None and neighbour.get("video_verified") is False:
        shown += ' <span class="note">(numbered, not checked)</span>'
    start = neighbour["start_s"]
    episode = neighbour["episode"]
    return (
        f'<tr><td class="num">{rank}</td><td>{picture}</td><td>{clip}</td>'
        f'<td class="path" title="{escape(neighbour.get("video") or "")}">{shown}</td>'
        f'<td class="num">{"-" if episode is None else episode}</td>'
        f'<td class="num">{neighbour["row"]}</td>'
        f'<td class="num">{"-" if start is None else f"{start:.2f} s"}</td>'
        f'<td class="num">{neighbour["cosine"]:.3f}</td>'
        f"<td>{escape(neighbour['task'] or '')}</td></tr>"
    )


def goal_orders(summary: dict) -> dict[str, list[int]]:
    """The goal list's two orders: by task (then label), and by margin, least certain first
    (goals without a reach last, in number order)."""
    goals = summary["goals"]
    by_task = sorted(range(len(goals)), key=lambda n: (goals[n]["task"], goals[n]["label"]))

    def margin(n: int):
        reach = goals[n].get("reach")
        return (reach is None, reach["margin"] if reach else 0.0, n)

    return {"task": by_task, "margin": sorted(range(len(goals)), key=margin)}


def render_pages(summary: dict) -> dict[str, str]:
    """{file name in the report folder: its HTML}."""
    orders = goal_orders(summary)
    pages = {
        "index.html": _index(summary, orders["task"], "task"),
        "by_margin.html": _index(summary, orders["margin"], "margin"),
    }
    for number in range(len(summary["goals"])):
        pages[f"goals/goal{number}.html"] = _goal_page(summary, number)
    return pages
