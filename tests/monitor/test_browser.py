"""The live console in a real browser (headless Chromium driven by playwright) beside a
realtime simulated run: the page loads without console errors, its traces advance, a mark
made on it is recorded in events.jsonl, drawn on its traces and in the processed report;
hold freezes the references until resume, next goes to the next stage, and abort from it
ends the run in its safe state with the reason "operator abort"."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from browserrun import CHROMIUM, launch_chromium, start_monitored_run
from conftest import small_protocol

from elps.cli.process import process_main
from elps.rundir import read_events, read_metadata
from elps.runs import open_run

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


def _operator(run_dir, action):
    """The loop's acknowledgements of ``action`` so far (events of kind "operator")."""
    return [e for e in _events(run_dir, "operator") if e.get("action") == action]


def _click_and_wait(page, run_dir, action: str) -> dict:
    """Click the action's button; the loop's event for it, once the page says it recorded it."""
    page.click(f"#{action}-button")
    (event,) = _wait(lambda: _operator(run_dir, action), 10, f"{action} in events.jsonl")
    assert "refused" not in event and event["client"].startswith("http 127.0.0.1:")
    _wait(lambda: f"{action} recorded" in page.locator("#action-result").text_content(), 10,
          f"the page's acknowledgement of {action}")  # fmt: skip
    return event


@pytest.fixture
def browser():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        chromium = launch_chromium(playwright)
        yield chromium
        chromium.close()


def test_the_page_follows_a_run_marks_holds_resumes_goes_on_and_aborts_it(
    browser, write_protocol, tmp_path
):
    # dP ramps through the first stage, so that a hold that does not freeze it shows
    ramp = {"type": "ramp", "start": 0.2, "end": 2.0}
    stages = [
        {"name": "baseline", "duration_s": 40, "dP": ramp, "Pavg": 3},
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
        # drawn on every trace of the last 60 s and of the whole run: a line, its number, its note
        for plot in ("plot-dp", "plot-pavg", "plot-p12", "plot-x", "plot-run"):
            shown = _wait(lambda p=plot: page.evaluate(f"window.elps.marksShown['{p}']"), 10,
                          f"the mark on {plot}")  # fmt: skip
            assert len(shown) == 1 and shown[0].startswith("1 papaverine"), (plot, shown)

        hold = _click_and_wait(page, run_dir, "hold")
        time.sleep(1.5)  # the ramp would have moved dP_ref by 0.07 cmH2O meanwhile
        resume = _click_and_wait(page, run_dir, "resume")
        assert page.locator("#stage-name").text_content() == "baseline"
        time.sleep(1.0)  # the ramp goes on
        following = _click_and_wait(page, run_dir, "next")
        _wait(lambda: page.locator("#stage-name").text_content() == "flow", 10, "the next stage")
        assert following["t_host_s"] < 30.0  # well before the first stage's 40 s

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

    ds = open_run(run_dir)
    dP_ref, stage = ds["dP_ref"].to_numpy(), ds["stage"].to_numpy()
    # an action applies from the tick its event names (commands are polled before the tick)
    held = dP_ref[hold["tick"] : resume["tick"] + 1]
    assert held.size > 100 and np.ptp(held) == 0.0  # frozen from hold to resume
    assert dP_ref[hold["tick"]] > dP_ref[hold["tick"] - 160] + 0.03  # moving before
    assert dP_ref[following["tick"] - 1] > dP_ref[resume["tick"]] + 0.03  # and after
    assert np.all(stage[: following["tick"]] == 0) and np.all(stage[following["tick"] :] == 1)

    assert process_main([str(run_dir), "--quiet"]) == 0
    report = (run_dir / "processed" / "report.html").read_text()
    assert json.dumps(NOTE)[1:-1] in report or "papaverine 10 µM &lt;b&gt;added&lt;/b&gt;" in report
