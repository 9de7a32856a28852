"""The /sync marker page: served bits equal OpenCV's dictionary, and in real headless
Chromium the page shows changing DICT_4X4_1000 markers that OpenCV reads."""

from __future__ import annotations

import time

import cv2
import httpx
import numpy as np
import pytest

from server.pipeline.sync_detect import frame_id, make_detector
from synth.live import start_server


@pytest.fixture(scope="module")
def server_url(tmp_path_factory):
    """The real server (uvicorn on loopback); /sync needs no token."""
    tmp = tmp_path_factory.mktemp("sync-page")
    proc = start_server(tmp / "server-data", log_path=tmp / "server.log")
    yield proc.url
    proc.stop()


@pytest.fixture(scope="module")
def client(server_url):
    with httpx.Client(base_url=server_url, timeout=30) as c:
        yield c


def test_page_and_bits(client):
    page = client.get("/sync")
    assert page.status_code == 200
    assert "<canvas" in page.text and "fullscreen" in page.text.lower()
    assert "dwellMinMs: 80.0" in page.text
    bits = client.get("/sync/markers.json").json()["bits"]
    assert sorted(map(int, bits)) == list(range(100, 1000))
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    for marker_id in (100, 517, 999):
        img = cv2.aruco.generateImageMarker(dictionary, marker_id, 6)
        expected = "".join("1" if v > 127 else "0" for v in img[1:5, 1:5].ravel())
        assert bits[str(marker_id)] == expected
    assert client.get("/sync", params={"dwell_min_ms": 200, "dwell_max_ms": 100}).status_code == 422
    assert client.get("/sync/sync.js").headers["content-type"].startswith("text/javascript")


@pytest.mark.browser
def test_chromium_shows_changing_markers_opencv_reads(browser, server_url):
    page = browser.new_page(viewport={"width": 480, "height": 360})
    page.goto(server_url + "/sync")
    page.wait_for_function("document.body.dataset.markerId !== undefined", timeout=60_000)
    detector = make_detector()
    seen: list[int] = []
    deadline = time.monotonic() + 60  # generous: the machine may be loaded
    while len(set(seen)) < 4 and time.monotonic() < deadline:
        png = page.screenshot()
        gray = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
        marker = frame_id(detector, gray)
        if marker != -1:
            seen.append(marker)
        page.wait_for_timeout(120)
    assert len(set(seen)) >= 4, seen
    assert all(100 <= m <= 999 for m in seen)
    # the hint tells what to do; the page asks for fullscreen on click
    assert "Click for fullscreen" in page.inner_text("#hint")
    page.close()
