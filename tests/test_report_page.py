"""The HTML report, read back as a parsed page: runs in the paper's mode order, plots with
intervals, SR by length, and the trace viewer (outcomes, the expert's option, where the
agent left the reference path, whole captions)."""

from __future__ import annotations

import base64
import json
import struct
from html.parser import HTMLParser
from pathlib import Path

import pytest

from dvvln.eval.config import write_config
from dvvln.eval.experiments import ablate
from dvvln.eval.report import build_report, paper_order
from dvvln.eval.report_episodes import bucket_edges, departure, teacher_outcome
from dvvln.eval.report_plots import ratio_interval
from dvvln.eval.setup import EvalSettings, load_eval_data
from tests.conftest import LINE_NODES
from tests.runner_helpers import rule_backend

VOID = {"br", "img", "meta", "input", "hr", "link", "source", "wbr"}


class Element:
    def __init__(self, tag: str, attrs: dict, parent=None):
        self.tag, self.attrs, self.parent, self.children, self.parts = tag, attrs, parent, [], []

    @property
    def classes(self) -> set[str]:
        return set((self.attrs.get("class") or "").split())

    def text(self) -> str:
        return "".join(p if isinstance(p, str) else p.text() for p in self.parts)

    def iter(self):
        for child in self.children:
            yield child
            yield from child.iter()

    def find_all(self, tag: str, cls: str | None = None, **attrs) -> list["Element"]:
        return [e for e in self.iter() if e.tag == tag and (cls is None or cls in e.classes)
                and all(e.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())]

    def find(self, tag: str, cls: str | None = None, **attrs) -> "Element":
        found = self.find_all(tag, cls, **attrs)
        assert found, f"no <{tag} class={cls} {attrs}>"
        return found[0]


class _Builder(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.root = self.current = Element("#root", {})

    def handle_starttag(self, tag, attrs):
        element = Element(tag, {k: (v if v is not None else "") for k, v in attrs}, self.current)
        self.current.children.append(element)
        self.current.parts.append(element)
        if tag not in VOID:
            self.current = element

    def handle_startendtag(self, tag, attrs):
        self.handle_starttag(tag, attrs)
        if tag not in VOID:
            self.current = self.current.parent

    def handle_endtag(self, tag):
        node = self.current
        while node is not None and node.tag != tag:
            node = node.parent
        if node is not None and node.parent is not None:
            self.current = node.parent

    def handle_data(self, data):
        self.current.parts.append(data)


def parse_page(text: str) -> Element:
    """The page as a tree of elements (the standard library's parser, no dependency)."""
    builder = _Builder()
    builder.feed(text)
    builder.close()
    return builder.root


def metrics_rows(page: Element) -> list[str]:
    """The run names of the metrics table, top to bottom."""
    return [row.children[0].text() for row in page.find("table", id="metrics").find_all("tr")[1:]]


def option_letter(li: Element) -> str:
    """The letter of an option item (its own text, after the badges)."""
    return "".join(p for p in li.parts if isinstance(p, str)).strip().partition(". ")[0]


def png_size(src: str) -> tuple[int, int]:
    """Width and height of a PNG data URI (from its IHDR chunk); (0, 0) if it is not one."""
    prefix = "data:image/png;base64,"
    if not src.startswith(prefix):
        return 0, 0
    data = base64.b64decode(src[len(prefix):])
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return 0, 0
    return struct.unpack(">II", data[16:24])


LONG = ("a long hallway with a wooden bench, a tall green plant, a framed painting of the sea and an open door "
        "at its far end, seen from {vp} in sector {k}")


def add_captions(root: Path) -> None:
    """Summarized NavGPT captions (8 sectors, each much longer than the prompts keep) for every viewpoint."""
    folder = root / "NavGPT" / "observations_list_summarized"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scanA.json").write_text(json.dumps({vp: [LONG.format(vp=vp, k=k) for k in range(8)] for vp in LINE_NODES}))


MODES = ["dual-ev", "dual", "greedy", "vote"]  # not the paper's order


@pytest.fixture
def ablation(line_world, tmp_path):
    add_captions(line_world)
    settings = EvalSettings(split="val_seen", K=4, P=2, R=1, caption_words=3)
    ablate(rule_backend(), load_eval_data(line_world, settings), settings, tmp_path / "abl", modes=MODES)
    write_config(tmp_path / "abl", settings, data=line_world, command="ablate")
    return tmp_path / "abl"


def test_paper_order_sorts_modes_within_each_group():
    names = ["T0.5/dual-oracle0.8", "T0.5/vote", "custom", "dual-adaptive", "dual-ev", "dual-model", "dual-oracle1",
             "greedy", "mev-oracle0.8", "per-sample/dual-model", "tfv-oracle0.8", "vote"]
    assert paper_order(names) == [
        "greedy", "vote", "tfv-oracle0.8", "mev-oracle0.8", "dual-model", "dual-oracle1", "dual-ev", "dual-adaptive",
        "custom", "T0.5/vote", "T0.5/dual-oracle0.8", "per-sample/dual-model"]
    assert paper_order(["zeta", "alpha"]) == ["zeta", "alpha"]  # unknown modes keep their order


def test_report_shows_runs_in_the_paper_order_with_plots_and_buckets(ablation):
    text = build_report(ablation).read_text()
    page = parse_page(text)
    assert metrics_rows(page) == ["greedy", "vote", "dual", "dual-ev"]
    images = {img.attrs["alt"]: png_size(img.attrs["src"]) for img in page.find_all("img")}
    for key in ("SR (%)", "SPL (%)", "nDTW (%)", "wall ms per decision", "backend calls per decision",
                "SR by reference path length", "SR by instruction length"):
        (alt,) = [a for a in images if a.startswith(key)]
        assert min(images[alt]) > 0, alt
    buckets = page.find_all("table", "buckets")
    assert len(buckets) == 2 and all(len(t.find_all("tr")) == 1 + len(MODES) for t in buckets)
    # cost per decision with an interval, the same point as metrics.json's
    metrics = json.loads((ablation / "dual" / "metrics.json").read_text())
    row = next(r for r in page.find("table", id="metrics").find_all("tr") if r.children[0].text() == "dual")
    calls = row.children[1 + 1 + 8 + 1].text()  # run, episodes, 8 metrics, wall ms, then backend calls
    assert calls.startswith(f"{metrics['cost_per_decision']['backend_calls']:.2f} [")
    assert build_report(ablation).read_text() == text  # the same run folder, the same page


def test_trace_viewer_shows_outcomes_experts_departures_and_whole_captions(ablation):
    page = parse_page(build_report(ablation).read_text())
    traces = page.find_all("section", "trace")
    records = [json.loads(line) for line in (ablation / "dual" / "results.jsonl").read_text().splitlines()]
    assert len(traces) == len(MODES) * len(records)
    assert [t.attrs.get("hidden") is None for t in traces].count(True) == 1  # the first one is shown
    shown = traces[0]
    assert shown.find("b", "outcome").text() in ("success", "failure")
    assert "NE " in shown.find("p", "facts").text() and "ended by " in shown.find("p", "facts").text()
    experts = [li for t in traces for li in t.find_all("li", "expert")]
    assert experts and all(li.find("span", "expert").text() == "expert" for li in experts)
    # the expert is the teacher's letter the trace recorded
    first_step = next(r for r in records)["steps"][0]
    dual = [t for t in traces if t.attrs["data-run"] == "2"]
    assert [option_letter(li) for li in dual[0].find_all("div", "step")[0].find_all("li", "expert")] == first_step["teacher"]
    # where an episode left the reference path, its step is marked
    facts = " ".join(t.find("p", "facts").text() for t in traces)
    assert "left the reference path at step" in facts and "stayed on the reference path" in facts
    for t in traces:
        if "left the reference path at step" in t.find("p", "facts").text():
            assert t.find_all("div", "left") and t.find("span", "left").text() == "left the reference path here"
    # whole captions: the prompts had 3 words of each, the viewer shows all of them
    options = [li.text() for t in traces for li in t.find_all("li")]
    assert any("and an open door at its far end, seen from " in o for o in options)
    assert not any(o.endswith("a long hallway>") for o in options)
    assert any("a long hallway>" in o for r in records for s in r["steps"] for o in s["options"])  # what the run recorded
    assert page.find_all("table", "outcomes")


def test_without_its_data_the_report_shows_what_the_run_recorded(ablation, tmp_path):
    (ablation / "config.toml").unlink()
    text = build_report(ablation).read_text()
    page = parse_page(text)
    assert metrics_rows(page) == ["greedy", "vote", "dual", "dual-ev"]
    assert "shortened to 3 words" in text and "SR by reference path length" not in text
    assert "SR by instruction length" in text
    words = [t.find("b", "outcome").text() for t in page.find_all("section", "trace")]
    assert set(words) <= {"success", "failure", "unknown"}
    assert page.find_all("li", "expert")  # the teacher's letters are in the traces themselves


def test_teacher_outcome_and_departure_from_the_traces_alone():
    stop = {"viewpoint": "C", "choice": "A", "targets": {"A": None, "B": "D"}, "teacher": ["A"]}
    assert teacher_outcome({"steps": [stop]}) == {"success": True, "source": "teacher"}
    assert teacher_outcome({"steps": [dict(stop, teacher=["B"])]})["success"] is False
    assert teacher_outcome({"steps": [dict(stop, choice="B")]})["success"] is None  # it never stopped
    steps = [{"viewpoint": "A", "choice": "B", "targets": {"A": None, "B": "B"}, "teacher": ["B"]},
             {"viewpoint": "B", "choice": "C", "targets": {"A": None, "B": "A", "C": "E", "D": "C"}, "teacher": ["D"]}]
    assert departure(steps, ["A", "B", "C"]) == {"step": 1, "expert": "D", "by": "reference path"}
    assert departure(steps, None) == {"step": 1, "expert": "D", "by": "teacher"}
    assert departure(steps[:1], ["A", "B"]) is None
    assert departure(steps[:1], ["A"])["step"] == 0  # went on past the path's end


def test_intervals_are_seeded_bootstraps_around_the_point():
    value, low, high = ratio_interval([1.0, 2.0, 6.0], [1, 2, 3])
    assert value == pytest.approx(1.5) and low <= value <= high
    assert ratio_interval([1.0, 2.0, 6.0], [1, 2, 3]) == [value, low, high]
    assert ratio_interval([], []) is None
    assert bucket_edges([5, 5, 5]) == [] and bucket_edges([1, 2, 3, 4, 5, 6]) == [3, 5]
