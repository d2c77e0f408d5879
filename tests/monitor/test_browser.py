"""The live console in a real browser (headless Chromium driven by playwright) beside a
realtime simulated run: the page loads without console errors, its traces advance, a mark
made on it is recorded in events.jsonl and in the processed report, and abort from it ends
the run in its safe state with the reason "operator abort"."""

from __future__ import annotations

import json
import time

import pytest
from browserrun import CHROMIUM, launch_chromium, start_monitored_run
from conftest import small_protocol

from elps.cli.process import process_main
from elps.rundir import read_events, read_metadata

pytestmark = pytest.mark.slow

NOTE = "papaverine 10 µM <b>added</b>"  # markup stays text


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _events(run_dir, kind):
    return [e for e in read_events(run_dir / "events.jsonl") if e.get("kind") == kind]


@pytest.fixture
def browser():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        chromium = launch_chromium(playwright)
        yield chromium
        chromium.close()


def test_the_page_follows_a_run_records_a_mark_and_aborts_it(browser, write_protocol, tmp_path):
    stages = [
        {"name": "baseline", "duration_s": 40, "dP": 0.5, "Pavg": 3},
        {"name": "flow", "duration_s": 40, "dP": 1.0, "Pavg": 3},
    ]
    protocol = write_protocol(small_protocol(*stages, camera=True))
    run_dir = tmp_path / "run"
    process, url = start_monitored_run(protocol, run_dir)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        problems = []
        page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda exc: problems.append(str(exc)))
        page.on("dialog", lambda dialog: dialog.accept())
        page.goto(url)
        # polled from here: the page's CSP forbids the eval that wait_for_function needs
        _wait(lambda: page.evaluate("window.elps.ticks > 0 && window.elps.frames > 0"), 30, "data")
        first = page.evaluate("window.elps.lastTickT")
        time.sleep(1.5)
        assert page.evaluate("window.elps.lastTickT") > first + 1.0  # the traces advance
        assert page.locator("#stage-name").text_content() == "baseline"

        page.fill("#mark-note", NOTE)
        page.click("#mark-button")
        marks = _wait(lambda: _events(run_dir, "mark"), 10, "the mark in events.jsonl")
        assert marks[0]["note"] == NOTE and marks[0]["client"].startswith("http 127.0.0.1:")
        _wait(lambda: "recorded" in page.locator("#action-result").text_content(), 10, "ack")
        assert NOTE in page.locator("#events tbody").text_content()

        page.click("#abort-button")
        assert process.wait(30) == 1
        _wait(lambda: page.evaluate("window.elps.status") == "aborted", 10, "the page's status")
        assert problems == []
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()
        process.stdout.close()
        process.stderr.close()

    metadata = read_metadata(run_dir)
    assert (metadata["status"], metadata["reason"]) == ("aborted", "operator abort")
    kinds = [e["kind"] for e in read_events(run_dir / "events.jsonl")]
    assert "safe_state" in kinds
    assert kinds.index("safe_state") > kinds.index("operator")
    operator = [e for e in _events(run_dir, "operator") if e["action"] == "abort"]
    assert operator and operator[0]["client"].startswith("http 127.0.0.1:")

    assert process_main([str(run_dir), "--quiet"]) == 0
    report = (run_dir / "processed" / "report.html").read_text()
    assert json.dumps(NOTE)[1:-1] in report or "papaverine 10 µM &lt;b&gt;added&lt;/b&gt;" in report
