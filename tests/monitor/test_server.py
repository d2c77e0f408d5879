"""The monitor's web server (elps.monitor.server) against a fake feed and a real finished run:
what it serves, to whom, and which actions it forwards (docs/monitor.md, "Security")."""

from __future__ import annotations

import json
import re
import time

import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx2")

from conftest import small_protocol  # noqa: E402
from fakes import FakeFeed, frame, make_live_run_dir, tick  # noqa: E402
from starlette.testclient import TestClient  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from elps.acquisition.session import acquire  # noqa: E402
from elps.monitor.server import STATIC_DIR, Access, create_app, loopback_names  # noqa: E402
from elps.monitor.sources import LiveSource, ReviewSource  # noqa: E402

PORT = 8765
LOOPBACK = f"http://127.0.0.1:{PORT}"
WS = f"ws://127.0.0.1:{PORT}"
TOKEN = "t0ken-for-the-test"
JSON = {"Content-Type": "application/json"}


def _client(source, token=None, base_url=LOOPBACK) -> TestClient:
    hosts = loopback_names(PORT) if token is None else frozenset()
    return TestClient(create_app(source, Access(token, hosts)), base_url=base_url)


@pytest.fixture
def feed():
    return FakeFeed()


@pytest.fixture
def live(tmp_path, feed):
    return LiveSource(make_live_run_dir(tmp_path), subscribe=lambda run_dir: feed)


def _wait_attached(source: LiveSource) -> None:
    deadline = time.monotonic() + 5
    while source.snapshot().get("waiting"):
        assert time.monotonic() < deadline, "the live source never attached"
        time.sleep(0.01)


# --- what is served -----------------------------------------------------------------------


def test_the_page_and_every_asset_it_loads_are_served_from_the_package(live):
    with _client(live) as client:
        page = client.get("/")
        assert page.status_code == 200
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert page.headers["x-frame-options"] == "DENY"
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        assert set(assets) >= {"/static/app.js", "/static/uPlot.iife.min.js", "/static/app.css"}
        for asset in assets:
            if asset.startswith("data:"):
                continue
            assert asset.startswith("/static/"), asset
            assert client.get(asset).status_code == 200, asset
        assert (STATIC_DIR / "uPlot.LICENSE").read_text().startswith("The MIT License")


def test_no_external_url_in_the_page_its_script_or_styles():
    for name in ("index.html", "app.js", "app.css"):
        text = (STATIC_DIR / name).read_text()
        assert not re.search(r"https?://|//cdn|@import", text), name
    bundled = (STATIC_DIR / "uPlot.iife.min.js").read_text()
    banner, _, code = bundled.partition("\n")  # "/*! https://github.com/leeoniya/uPlot ... */"
    assert banner.startswith("/*!") and banner.endswith("*/")
    assert not re.search(r"https?://", code)


# --- token, host and origin ----------------------------------------------------------------


def test_a_server_off_loopback_answers_403_without_the_token(live, feed):
    with _client(live, token=TOKEN, base_url="http://192.0.2.10:8765") as client:
        assert client.get("/").status_code == 403
        assert client.get("/?token=wrong").status_code == 403
        assert client.get(f"/?token={TOKEN}").status_code == 200
        # the package's own files carry no run data
        assert client.get("/static/app.js").status_code == 200
        _wait_attached(live)
        post = client.post("/api/action/hold", json={}, headers={"X-ELPS-Token": "wrong"})
        assert post.status_code == 403
        assert client.post("/api/action/hold", json={}).status_code == 403
        assert feed.sent == []
        ok = client.post("/api/action/hold", json={}, headers={"X-ELPS-Token": TOKEN})
        assert ok.status_code == 200
        assert [c["op"] for c in feed.sent] == ["hold"]
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect(f"{WS}/ws") as ws:
                ws.receive_json()
        with client.websocket_connect(f"/ws?token={TOKEN}") as ws:
            assert ws.receive_json()["type"] == "snapshot"


def test_on_loopback_a_host_header_naming_another_site_is_refused(live):
    """A DNS-rebinding page reaches 127.0.0.1 under its own name: its Host header gives it
    away."""
    with _client(live) as client:
        assert client.get("/", headers={"Host": f"evil.example:{PORT}"}).status_code == 403
        assert client.get("/", headers={"Host": f"localhost:{PORT}"}).status_code == 200


def test_a_cross_site_post_is_refused_and_a_same_origin_one_goes_through(live, feed):
    with _client(live) as client:
        _wait_attached(live)
        foreign = {**JSON, "Origin": "http://evil.example"}
        assert client.post("/api/action/abort", content="{}", headers=foreign).status_code == 403
        same = {**JSON, "Origin": LOOPBACK}
        assert client.post("/api/action/abort", content="{}", headers=same).status_code == 200
        assert [c["op"] for c in feed.sent] == ["abort"]
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect(
                f"{WS}/ws", headers={"Origin": "http://evil.example"}
            ) as ws:
                ws.receive_json()


# --- actions ---------------------------------------------------------------------------------


def test_actions_are_post_only_with_a_json_body(live, feed):
    with _client(live) as client:
        _wait_attached(live)
        assert client.get("/api/action/abort").status_code == 405
        plain = client.post(
            "/api/action/abort", content="{}", headers={"Content-Type": "text/plain"}
        )
        assert plain.status_code == 415
        assert client.post("/api/action/abort", content="{", headers=JSON).status_code == 400
        assert client.post("/api/action/launch", json={}).status_code == 404
        assert feed.sent == []


@pytest.mark.parametrize(
    ("note", "reason"),
    [
        ("x" * 10_000, "at most 500"),
        ("x" * 501, "at most 500"),
        ("drug\nadded", "control characters"),
        ("bell\x07", "control characters"),
        ("   ", "needs a note"),
    ],
)
def test_a_bad_mark_is_a_400_with_the_reason_and_never_reaches_the_run(live, feed, note, reason):
    with _client(live) as client:
        _wait_attached(live)
        response = client.post("/api/action/mark", json={"note": note})
        assert response.status_code == 400
        assert reason in response.json()["error"]
        assert feed.sent == []


def test_an_action_is_forwarded_with_the_browsers_address(live, feed):
    with _client(live) as client:
        _wait_attached(live)
        response = client.post("/api/action/mark", json={"note": "papaverine 10 µM added"})
        assert response.status_code == 200
        assert response.json() == {"id": "id1", "op": "mark"}
    assert feed.sent == [
        {"op": "mark", "note": "papaverine 10 µM added", "client": "http testclient:50000"}
    ]


def test_before_the_run_starts_the_page_waits_and_actions_are_refused(tmp_path, feed):
    run_dir = make_live_run_dir(tmp_path)
    (run_dir / "live.json").unlink()
    source = LiveSource(run_dir, subscribe=lambda d: feed)
    with _client(source) as client:
        with client.websocket_connect(f"{WS}/ws") as ws:
            assert ws.receive_json()["waiting"] is True
        response = client.post("/api/action/abort", json={})
        assert response.status_code == 409
        assert "not started" in response.json()["error"]
    assert feed.sent == []


# --- the stream ------------------------------------------------------------------------------


def test_a_page_gets_a_snapshot_then_the_feeds_updates(live, feed):
    with _client(live) as client:
        _wait_attached(live)
        with client.websocket_connect(f"{WS}/ws") as ws:
            snapshot = ws.receive_json()
            assert snapshot["type"] == "snapshot" and snapshot["mode"] == "live"
            assert [s["name"] for s in snapshot["stages"]] == ["baseline", "ramp"]
            feed.put(tick(0.5), tick(0.6, dP=1.2), frame(0.6))
            update = ws.receive_json()
            while not update.get("frame"):
                update = ws.receive_json()
    assert update["type"] == "update"
    assert update["frame"]["width"] == 160 and update["frame"]["jpeg"]
    walls = update["frame"]["walls"]
    assert all(len(walls[w]) >= 10 for w in ("outer_low", "outer_high", "inner_low", "inner_high"))
    assert update["frame"]["outer_um"] == pytest.approx(680, rel=0.03)
    assert update["frame"]["inner_um"] == pytest.approx(500, rel=0.03)


# --- review ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A 3 s simulated run with a camera, with one mark written into its events."""
    out = tmp_path_factory.mktemp("review") / "run"
    protocol = tmp_path_factory.mktemp("protocol") / "p.yaml"
    import yaml

    protocol.write_text(yaml.safe_dump(small_protocol(camera=True)))
    acquire(protocol, out, progress=False)
    with (out / "events.jsonl").open("a") as events:  # as the loop writes a page's mark
        mark = {"t_host_s": 1.25, "tick": 200, "kind": "mark", "message": "drug", "note": "drug"}
        events.write(json.dumps(mark) + "\n")
    return out


def test_review_serves_the_whole_run_and_the_frame_at_a_time_with_its_walls(finished_run):
    source = ReviewSource(finished_run)
    with _client(source) as client:
        with client.websocket_connect(f"{WS}/ws") as ws:
            snapshot = ws.receive_json()
        assert snapshot["mode"] == "review" and snapshot["status"]["status"] == "completed"
        assert snapshot["duration_s"] == pytest.approx(3.0, abs=0.05)
        assert len(snapshot["history"]["t"]) > 100
        assert any(e["kind"] == "safe_state" for e in snapshot["events"])
        assert snapshot["marks"] == [{"n": 1, "t": 1.25, "label": "drug"}]  # drawn on the traces
        found = client.get("/api/frame", params={"t": 1.5})
        assert found.status_code == 200
        shown = found.json()
        assert shown["t"] == pytest.approx(1.5, abs=0.05)
        assert len(shown["walls"]["outer_low"]) >= 10
        assert shown["outer_um"] > shown["inner_um"] > 0
        assert client.get("/api/frame", params={"t": "soon"}).status_code == 400
        refused = client.post("/api/action/abort", json={})
        assert refused.status_code == 409 and "review" in refused.json()["error"]
