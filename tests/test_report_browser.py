"""The report of a real tiny run, rendered by headless Chromium: the DOM after its scripts
ran shows the metrics table in the paper's order, decoded plot images, and the trace
viewer with an outcome and the expert's option. Skipped where no Chromium is installed
(.ci/run installs Debian's)."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.eval.report import build_report
from tests.test_report_page import add_captions, metrics_rows, option_letter, parse_page

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# after the page's load event, every image's decoded size, written into the DOM for --dump-dom
PROBE = ("<script>window.addEventListener('load',()=>{const p=document.createElement('pre');p.id='probe';"
         "p.textContent=JSON.stringify([...document.images].map(i=>[i.alt,i.naturalWidth,i.naturalHeight]));"
         "document.body.appendChild(p);});</script>")


BROWSER = next((path for path in map(shutil.which, BROWSERS) if path), None)
pytestmark = pytest.mark.skipif(BROWSER is None, reason="no chromium binary found (apt-get install chromium)")


def render(browser: str, page, profile) -> str:
    """The DOM of a local page after its scripts ran."""
    args = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={profile}", "--virtual-time-budget=5000", "--dump-dom", page.as_uri()]
    done = subprocess.run(args, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_the_report_of_a_tiny_run_renders_in_chromium(line_world, tiny_llama, tmp_path):
    add_captions(line_world)
    out = tmp_path / "abl"
    args = ["ablate", "--data", str(line_world), "--split", "val_seen", "--modes", "dual,greedy,vote",
            "--model", str(tiny_llama), "--out", str(out), "--K", "2", "--P", "2", "--R", "1", "--limit", "1",
            "--max-new-tokens", "6", "--seed", "3", "--caption-words", "3"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = build_report(out, tmp_path / "report.html")
    probed = tmp_path / "probed.html"
    probed.write_text(report.read_text().replace("</body>", PROBE + "</body>"))
    dom = parse_page(render(BROWSER, probed, tmp_path / "profile"))

    assert metrics_rows(dom) == ["greedy", "vote", "dual"]
    sizes = json.loads(dom.find("pre", id="probe").text())
    assert len(sizes) >= 5 and all(w > 0 and h > 0 for _, w, h in sizes), sizes
    assert {alt.split(" (")[0] for alt, _, _ in sizes} >= {"SR", "SPL", "nDTW"}
    # the viewer's script ran: episodes listed, exactly one trace shown, with its outcome and expert
    assert dom.find("select", id="episode").find_all("option")
    shown = [t for t in dom.find_all("section", "trace") if "hidden" not in t.attrs]
    assert len(shown) == 1
    assert shown[0].find("b", "outcome").text() in ("success", "failure")
    experts = shown[0].find_all("li", "expert")
    assert experts and all(option_letter(li) for li in experts)
    record = json.loads((out / "greedy" / "results.jsonl").read_text().splitlines()[0])
    assert option_letter(experts[0]) == record["steps"][0]["teacher"][0]
    assert "at its far end" in shown[0].text()  # whole captions
