"""The report's pages from a summary written by hand: every table cell, link, media element,
warning and note read back through the standard library's HTML parser. Milliseconds; the
browser test (tests/test_inspect_browser.py) checks what a browser makes of the same pages."""

import re
from html.parser import HTMLParser

from policy_bridge.inspect.page import STYLE, render_pages


class Parsed(HTMLParser):
    """The tables (rows of cell texts), the elements with their attributes, and the text."""

    def __init__(self):
        super().__init__()
        self.tables, self.elements, self.chunks, self.stray = [], [], [], []
        self.headings, self.paragraphs = [], []
        self._row = self._cell = self._open = None
        self._depth = 0  # Elements open inside <body>.
        self._tables = 0  # Tables open.

    def handle_starttag(self, tag, attributes):
        self.elements.append((tag, dict(attributes)))
        if self._depth or tag not in ("html", "head", "body"):
            self._depth += tag not in ("meta", "img", "br")
        if tag in ("h1", "h2", "h3", "p"):
            self._open = (tag, [])
        if tag == "table":
            self.tables.append([])
            self._tables += 1
        elif tag == "tr":
            self._row = []
            self.tables[-1].append(self._row)
        elif tag in ("td", "th"):
            self._cell = []
            self._row.append(self._cell)

    def handle_endtag(self, tag):
        if self._depth and tag not in ("html", "body"):
            self._depth -= 1
        if self._open and tag == self._open[0]:
            text = " ".join("".join(self._open[1]).split())
            (self.paragraphs if tag == "p" else self.headings).append(text)
            self._open = None
        if tag in ("td", "th") and self._row is not None:
            self._row[-1] = " ".join("".join(self._cell).split())
            self._cell = None
        if tag in ("tr", "table"):
            self._row = None
        if tag == "table":
            self._tables -= 1

    def handle_data(self, data):
        self.chunks.append(data)
        if self._open:
            self._open[1].append(data)
        in_table = bool(self._tables) and self._row is None
        loose = not self._depth or in_table or (self._row is not None and self._cell is None)
        if loose and data.strip():
            self.stray.append(data.strip())  # Outside every element, or in a row's gaps.
        if self._cell is not None:
            self._cell.append(data)

    @property
    def text(self) -> str:
        return " ".join("".join(self.chunks).split())

    def attributes(self, tag: str) -> list[dict]:
        return [attributes for name, attributes in self.elements if name == tag]

    @classmethod
    def of(cls, html: str) -> "Parsed":
        parser = cls()
        parser.feed(html)
        parser.close()
        return parser


def neighbour(row, cosine, task, **extra):
    return {
        "row": row,
        "cosine": cosine,
        "episode": 1,
        "start_s": 2.5,
        "task": task,
        "video": f"/data/videos/{task}/clip1.mkv",
        "video_shown": f"{task}/clip1.mkv",
        "video_verified": True,
        "strip": f"strips/row{row}.jpg",
        "clip": f"clips/row{row}.webm",
        "strip_problem": None,
        **extra,
    }


def reach(top, share, margin, own, flagged, wide):
    return {
        "top_k_shares": {top: share, "other": round(1 - share, 6)},
        "top_share_shares": wide,
        "top_task": top,
        "margin": margin,
        "own_task_share": own,
        "flagged": flagged,
    }


def hand_summary() -> dict:
    histogram = [0] * 400
    histogram[390] = 5
    return {
        "version": "9.9",
        "goals_file": "g<1>.npz",
        "data": "DS",
        "rows": 12345,
        "dim": 512,
        "top_k": 2,
        "shown": "moments",
        "top_share_rows": 124,
        "collapse_cosine": 0.99,
        "own_task_share": 0.5,
        "zero_rows": [3, 9],
        "zero_row_count": 5,
        "warnings": ["episode 4: /v/x.mkv is no longer there"],
        "goals": [
            {
                "label": "dig/a",
                "file": "/p/dig/a.wav",
                "task": "dig",
                "modality": "audio",
                "prompt_audio": "prompts/goal0.wav",
                "histogram": histogram,
                "reach": reach("dig", 0.5, 0.0, 0.5, False, {"dig": 0.75, "swim": 0.25}),
                "neighbours": [
                    neighbour(7, 0.912, "dig"),
                    neighbour(9, 0.5, "swim", strip=None, clip=None, strip_problem="gone <x>"),
                ],
            },
            {
                "label": "swim/b",
                "file": "",
                "task": "swim",
                "modality": "visual",
                "prompt_audio": None,
                "histogram": histogram,
                "reach": reach("dig", 1.0, 1.0, 0.0, True, {"dig": 1.0}),
                "neighbours": [
                    neighbour(7, 0.9, "dig", video_verified=False),
                    neighbour(8, 0.8, "dig", episode=None, start_s=None, clip=None),
                ],
            },
            {
                "label": "swim/c",
                "file": "",
                "task": "swim",
                "modality": "unknown",
                "prompt_audio": None,
                "histogram": histogram,
                "neighbours": [neighbour(1, -0.25, None, video_shown=None, video=None)],
            },
        ],
        "goal_cosines": [[1.0, 0.995, -0.5], [0.995, 1.0, 0.25], [-0.5, 0.25, 1.0]],
        "collapsed": [
            {
                "goals": [0, 1],
                "labels": ["dig/a", "swim/b"],
                "tasks": ["dig", "swim"],
                "min_cosine": 0.995,
            }
        ],  # fmt: skip
        "task_reach": [
            {"task": "dig", "goals": 1, "own_share": 0.5, "flagged": 0},
            {"task": "swim", "goals": 2, "own_share": None, "flagged": 1},
        ],
        "map": {"rows_drawn": 12345},
    }


def test_the_pages_that_are_written():
    assert sorted(render_pages(hand_summary())) == [
        "by_margin.html",
        "goals/goal0.html",
        "goals/goal1.html",
        "goals/goal2.html",
        "index.html",
    ]


def test_the_index_by_hand():
    html = render_pages(hand_summary())["index.html"]
    page = Parsed.of(html)
    assert html.startswith('<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">')
    assert f"<title>steve-audio inspect</title><style>{STYLE}</style>" in html
    assert html.endswith("\n</body></html>\n")
    assert (
        "3 goals from g<1>.npz against 12,345 windows of DS (512-d): each goal's top 2 by cosine, "
        "one window a moment (windows of one video less than a window apart count as one, the "
        "nearest kept). steve-audio 9.9." in page.text
    )
    assert "g&lt;1&gt;.npz" in html
    warnings = [a for tag, a in page.elements if tag == "p" and a.get("class") == "warning"]
    assert len(warnings) == 2
    assert "episode 4: /v/x.mkv is no longer there" in page.text
    assert (
        "5 rows are all zeros (rows 3, 9, …): they have no direction, so their cosine to every "
        "goal is 0" in page.text
    )
    links = [a["href"] for a in page.attributes("a")]
    assert links[:3] == ["goals/goal0.html", "goals/goal1.html", "goals/goal2.html"]  # The nav.
    nav = html.split('<nav class="goals">', 1)[1].split("</nav>", 1)[0]
    assert re.fullmatch(r'(<a href="goals/goal\d+\.html">[^<]*</a>)+', nav), nav  # Links only.
    assert links[3:5] == ["goals/goal0.html", "goals/goal1.html"]  # The collapsed group.
    assert "by_margin.html" in links
    assert page.paragraphs[3:] == [
        "These goals have cosines of 0.99 or more with each other (through a chain of such "
        "pairs): the policy is asked for the same thing by each of them, whatever their prompts "
        "meant. Goals of different tasks in one group cannot tell those tasks apart. Goals "
        "collapse when the encoders do not tell the prompts apart: random-init weights do, and "
        "so do prompts that the AST hears alike.",
        "For the goals of each task: the share of their shown windows that are of their own "
        "task (the rows' own task), and how many goals have under 50 % of theirs there.",
        "Sorted by task; sort by margin. Top task: the task most of a goal's 2 shown windows "
        "belong to; margin: its share less the next task's.",
        "Cosines between the goals, goal numbers as in the table above (hover a cell for its "
        "goals and value); red is alike, blue opposite.",
        "The dataset's video rows in 2-D (PCA of unit rows, fitted on 12,345 of them), coloured "
        "by task where the rows have one; each goal a star labelled with its number.",
    ]
    assert page.stray == []
    assert page.headings == ["What the goals ask for", "Goals that collapse into one", "Tasks",
                             "Goals", "Between goals", "Map"]  # fmt: skip
    assert "Goals that collapse into one" in page.text
    assert "These goals have cosines of 0.99 or more with each other" in page.text
    assert "2 goals, 2 tasks, lowest cosine 0.9950: dig/a, swim/b" in page.text
    tasks, goals, heat = page.tables
    assert tasks == [
        ["task", "goals", "windows of its own task", "goals flagged"],
        ["dig", "1", "50 %", "0"],
        ["swim", "2", "not a task of any row", "1"],
    ]
    assert "have under 50 % of theirs there" in page.text
    assert goals[0] == ["#", "goal", "task", "modality", "top task", "share", "margin",
                        "own task", "top 1 %", "group", ""]  # fmt: skip
    assert goals[1:] == [
        ["0", "dig/a", "dig", "audio", "dig", "50 %", "0.00", "50 %", "dig 75 %", "1", ""],
        ["1", "swim/b", "swim", "visual", "dig", "100 %", "1.00", "0 %", "dig 100 %", "1",
         "mostly another task"],
        ["2", "swim/c", "swim", "unknown", "-", "-", "-", "-", "-", "", ""],
    ]  # fmt: skip
    assert "Sorted by task; sort by margin." in page.text
    assert "Top task: the task most of a goal's 2 shown windows belong to" in page.text
    # The heat map: a row a goal, its number first, every cell titled and, at 3 goals, valued.
    assert heat == [["0", "1.00", "0.99", "-0.50"], ["1", "0.99", "1.00", "0.25"],
                    ["2", "-0.50", "0.25", "1.00"]]  # fmt: skip
    cells = [a for tag, a in page.elements if tag == "td" and "title" in a]
    assert cells[1]["title"] == "dig/a · swim/b: 0.9950"
    assert cells[1]["style"] == "background:rgb(255,1,1);color:#fff;width:36px;height:36px"
    assert cells[5]["style"].startswith("background:rgb(255,191,191);color:#000;")
    images = page.attributes("img")
    assert images == [{"class": "map", "src": "map.png", "alt": images[0]["alt"]}]
    assert "fitted on 12,345 of them" in page.text


def test_the_index_by_margin_and_without_tasks():
    summary = hand_summary()
    page = Parsed.of(render_pages(summary)["by_margin.html"])
    assert [row[0] for row in page.tables[1][1:]] == ["0", "1", "2"]
    assert "Sorted by margin; sort by task." in page.text
    assert "index.html" in [a["href"] for a in page.attributes("a")]
    summary.update(task_reach=None, collapsed=[], warnings=[], zero_row_count=0, zero_rows=[])
    summary["shown"] = "ranking"
    page = Parsed.of(render_pages(summary)["index.html"])
    assert page.paragraphs[1] == (
        "The rows carry no task: which tasks the goals reach is not known (build the DS/ with "
        "tasks from the video folders)."
    )
    assert "Goals that collapse" not in page.text and "warning" not in str(page.elements)
    assert "each goal's top 2 by cosine, the plain ranking." in page.text
    assert page.stray == [] and page.headings == ["What the goals ask for", "Tasks", "Goals",
                                                  "Between goals", "Map"]  # fmt: skip
    summary.update(zero_row_count=2, zero_rows=[4, 8])  # Every zero row listed: no ellipsis.
    warning = Parsed.of(render_pages(summary)["index.html"]).paragraphs[1]
    assert warning == (
        "2 rows are all zeros (rows 4, 8): they have no direction, so their cosine to every "
        "goal is 0"
    )
    # Past 24 goals the cells keep only their titles; the cells share 900 px.
    summary["goals"] = summary["goals"][2:] * 30
    summary["goal_cosines"] = [[0.5] * 30 for _ in range(30)]
    heat = Parsed.of(render_pages(summary)["index.html"]).tables[-1]
    assert len(heat) == 30 and heat[0][1:] == [""] * 30
    cell = [a for t, a in Parsed.of(render_pages(summary)["index.html"]).elements if t == "td"][-1]
    assert cell["style"].endswith("width:30px;height:30px") and cell["title"].endswith(": 0.5000")


def test_a_goal_page_by_hand():
    pages = render_pages(hand_summary())
    page = Parsed.of(pages["goals/goal0.html"])
    assert "<title>steve-audio inspect: dig/a</title>" in pages["goals/goal0.html"]
    assert [a["href"] for a in page.attributes("a")] == [
        "../index.html",
        "../strips/row7.jpg",
    ]
    assert "audio goal, task dig, from /p/dig/a.wav" in page.text
    assert page.attributes("audio") == [
        {"controls": None, "preload": "metadata", "src": "../prompts/goal0.wav"}
    ]
    assert page.attributes("video") == [
        {"class": "clip", "controls": None, "preload": "metadata", "src": "../clips/row7.webm"}
    ]
    assert page.attributes("img") == [
        {"class": "strip", "src": "../strips/row7.jpg", "alt": "window 7"}
    ]
    assert (
        "Its 2 windows: dig 50 %, other 50 %; its top 1 % (124 rows): dig 75 %, swim 25 %. "
        "Top task dig, margin 0.00." in page.text
    )
    assert "mostly another task" not in page.text
    assert page.stray == [] and page.headings == ["dig/a"]
    assert page.paragraphs[-1] == (
        "Its 2 windows: dig 50 %, other 50 %; its top 1 % (124 rows): dig 75 %, swim 25 %. "
        "Top task dig, margin 0.00."
    )
    table = page.tables[0]
    assert table[0] == ["#", "frames", "clip", "video", "episode", "row", "time", "cosine",
                        "row's task"]  # fmt: skip
    assert table[1] == ["1", "", "", "dig/clip1.mkv", "1", "7", "2.50 s", "0.912", "dig"]
    assert table[2] == ["2", "gone <x>", "", "swim/clip1.mkv", "1", "9", "2.50 s", "0.500", "swim"]
    titles = [a["title"] for tag, a in page.elements if tag == "td" and "title" in a]
    assert titles == ["/data/videos/dig/clip1.mkv", "/data/videos/swim/clip1.mkv"]
    assert page.attributes("svg")[0]["width"] == "520"
    summary = hand_summary()
    summary["goals"][1]["reach"]["own_task_share"] = None  # Its task is no row's.
    assert Parsed.of(render_pages(summary)["index.html"]).tables[1][2][7] == "-"
    second = Parsed.of(pages["goals/goal1.html"])
    assert second.attributes("audio") == [] and "from -" in second.text
    assert "Top task dig, margin 1.00. mostly another task" in second.text
    assert second.tables[0][1][3] == "dig/clip1.mkv (numbered, not checked)"
    assert second.tables[0][2][4:7] == ["-", "8", "-"]
    third = Parsed.of(pages["goals/goal2.html"])
    assert third.tables[0][1][3] == "-" and third.tables[0][1][-1] == ""
    assert [a["title"] for t, a in third.elements if t == "td" and "title" in a] == [""]
    assert third.stray == [] and second.stray == []
    assert "Its " not in third.text  # No reach without the rows' tasks.


def test_the_heat_map_at_its_edges():
    summary = hand_summary()
    summary["goal_cosines"][0][1] = 0.6  # White ink only above 0.6.
    cells = [a for t, a in Parsed.of(render_pages(summary)["index.html"]).elements if t == "td"]
    heat = [a for a in cells if "title" in a]
    assert "color:#000" in heat[1]["style"] and "color:#fff" in heat[0]["style"]  # 0.6, 1.0.
    for count, shown, cell in ((24, True, 36), (25, False, 36), (300, False, 4)):
        summary["goals"] = (hand_summary()["goals"] * 100)[:count]
        summary["goal_cosines"] = [[0.25] * count for _ in range(count)]
        summary["collapsed"] = []
        parsed = Parsed.of(render_pages(summary)["index.html"])
        heat = parsed.tables[-1]
        assert len(heat) == count and (heat[0][1] == "0.25") is shown
        first = [a for t, a in parsed.elements if t == "td" and "title" in a][0]
        assert first["style"].endswith(f"width:{cell}px;height:{cell}px")
        assert parsed.stray == []
