"""The live demo page (``GET /demo``) in a real browser: Debian's Chromium, driven by Playwright
for Python, its camera a fake one fed from a video made here from the committed synthetic frame
``tests/data/hand_photos/demo_pointing.png`` (a hand pointing down at the table, made by
``make.py`` beside it). Against the real service: the page connects, frames flow, the overlay is
drawn (the page's state and the canvas's pixels), a click places an object, and pointing at it
ends in a ``selected`` event shown on the page; on a phone-sized touch screen the page fits and a
tap places an object; with API keys the page asks for one and streams once it is typed in; when
the service restarts the page reconnects by itself.

Skipped, with the reason, only where no Chromium is installed (``.ci/run`` installs Debian's).
``MMITF_DEMO_SCREENSHOT=docs/demo.png`` makes the desktop test save its screenshot there.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser, Page, sync_playwright

from .helpers import free_port, running_service

FRAME = Path(__file__).resolve().parent / "data" / "hand_photos" / "demo_pointing.png"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
HAND = (255, 59, 107)  # the first track's colour (demo.js COLOURS[0])
SELECTED = (57, 255, 20)  # the selected object's ring
WAIT_S = 60.0  # this machine can be slow; a page that works answers in well under a second

pytestmark = [
    pytest.mark.system,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="no Chromium installed: `apt-get install chromium` (.ci/run installs it)",
    ),
]


def write_y4m(png: Path, out: Path, frames: int = 30) -> None:
    """The frame as a Y4M video (4:2:0), what Chromium's fake camera reads and loops."""
    rgb = Image.open(png).convert("RGB")
    w, h = rgb.size
    ycc = np.asarray(rgb.convert("YCbCr"), dtype=np.float64)
    planes = [ycc[:, :, 0]] + [
        ycc[:, :, c].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3)) for c in (1, 2)
    ]
    frame = b"FRAME\n" + b"".join(np.round(p).astype(np.uint8).tobytes() for p in planes)
    with out.open("wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F30:1 Ip A1:1 C420jpeg\n".encode())
        for _ in range(frames):
            f.write(frame)


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Browser]:
    video = tmp_path_factory.mktemp("camera") / "demo_pointing.y4m"
    write_y4m(FRAME, video)
    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--use-fake-device-for-media-stream",
                "--use-fake-ui-for-media-stream",
                f"--use-file-for-fake-video-capture={video}",
            ],
        )
        yield b
        b.close()


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with running_service(tmp_path_factory.mktemp("demo")) as (_, port):
        yield f"http://localhost:{port}"


@contextlib.contextmanager
def open_page(browser: Browser, url: str, **context: Any) -> Iterator[tuple[Page, list[str]]]:
    """The page at ``url`` with the camera allowed; the console's errors and the page's
    exceptions (a Content-Security-Policy violation among them) are collected."""
    ctx = browser.new_context(**context)
    ctx.grant_permissions(["camera"])
    page = ctx.new_page()
    problems: list[str] = []
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto(url)
    try:
        yield page, problems
    finally:
        ctx.close()


def wait(page: Page, predicate: str, timeout_s: float = WAIT_S) -> Any:
    """Polls ``predicate`` (a JS function of no argument) until it is truthy. (Playwright's
    wait_for_function evaluates a string, which the page's policy rightly refuses.)"""
    deadline = time.monotonic() + timeout_s
    while True:
        value = page.evaluate(predicate)
        if value:
            return value
        if time.monotonic() > deadline:
            state = page.evaluate("() => JSON.stringify({...mmitfDemo, prediction: null})")
            raise AssertionError(f"{predicate} false after {timeout_s} s; page: {state[:2000]}")
        time.sleep(0.1)


def pixel(page: Page, x: float, y: float) -> tuple[int, int, int]:
    r, g, b = page.evaluate(
        "([x, y]) => Array.from(document.getElementById('view').getContext('2d')"
        ".getImageData(Math.round(x), Math.round(y), 1, 1).data).slice(0, 3)",
        [x, y],
    )
    return int(r), int(g), int(b)


def near(rgb: tuple[int, int, int], want: tuple[int, int, int], tol: int = 40) -> bool:
    return max(abs(a - b) for a, b in zip(rgb, want, strict=True)) <= tol


def to_client(page: Page, x: float, y: float) -> tuple[float, float]:
    """A point of the frame (the canvas's pixels) in the page's coordinates."""
    left, top, width, height, w, h = page.eval_on_selector(
        "#view",
        "e => { const r = e.getBoundingClientRect(); "
        "return [r.left, r.top, r.width, r.height, e.width, e.height]; }",
    )
    return left + x * width / w, top + y * height / h


def finger_line(page: Page) -> tuple[np.ndarray, np.ndarray]:
    """The first hand's index fingertip and its DIP -> TIP direction, from the page's answer."""
    lm = np.array(page.evaluate("() => mmitfDemo.prediction.hands[0].landmarks"))
    d = lm[8] - lm[7]
    return lm[8], d / np.linalg.norm(d)


def turned(d: np.ndarray, deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) @ d


def test_the_page_streams_draws_and_selects_what_the_hand_points_at(browser, service) -> None:  # type: ignore[no-untyped-def]
    with open_page(browser, f"{service}/demo", viewport={"width": 1200, "height": 800}) as (
        page,
        problems,
    ):
        assert page.title() == "mmitf: live pointing demo"
        page.click("#start")
        # connected, and frames flow both ways (no objects yet: the hand alone is answered)
        wait(page, "() => mmitfDemo.connected && mmitfDemo.answers >= 3")
        state = page.evaluate("() => ({frame: mmitfDemo.frame, sent: mmitfDemo.sent})")
        assert state["frame"] == [640, 480]
        assert state["sent"] >= 3
        wait(page, "() => mmitfDemo.prediction.hands.length === 1")
        assert page.evaluate("() => mmitfDemo.prediction.hands[0].pointing") is False
        # the overlay: the skeleton is drawn at the answer's landmarks, in the hand's colour
        wait(page, "() => mmitfDemo.drawn > 2")
        tip, d = finger_line(page)
        assert near(pixel(page, *tip), HAND), pixel(page, *tip)

        # two objects placed by clicking: a mug 60° off the finger's line, a ball on it
        on, off = tip + d * 150, tip + turned(d, 60) * 150
        for label, point in (("mug", off), ("ball", on)):
            page.fill("#label", label)
            page.mouse.click(*to_client(page, *point))
        placed = page.evaluate("() => mmitfDemo.objects")
        assert [o["label"] for o in placed] == ["mug", "ball"]
        for o, point in zip(placed, (off, on), strict=True):
            assert np.allclose(o["centroid"], point, atol=1.5), (o, point)
        assert page.locator("#objects li").count() == 2

        # the service answers with the objects, the hand points at the ball, and once the
        # point has been held the stream's `selected` names it: on the page and on the canvas
        wait(page, "() => Object.keys(mmitfDemo.selected).length > 0")
        selected = page.evaluate("() => Object.values(mmitfDemo.selected)")
        assert [s["label"] for s in selected] == ["ball"]
        event = page.evaluate("() => mmitfDemo.events.find(e => e.event === 'selected')")
        assert event["object"] == {"index": 1, "label": "ball"}
        assert event["held_ms"] >= 300  # the default hold
        hand = page.evaluate("() => mmitfDemo.prediction.hands[0]")
        assert hand["target"]["label"] == "ball"
        assert hand["ranking"][0]["probability"] > 0.6
        assert "selected ball" in page.inner_text("#events")
        assert "points at ball" in page.inner_text("#hands")
        wait(page, "() => mmitfDemo.drawn > 10")
        ring = on - np.array([22.0, 0.0])  # the selected ring, 22 px left of the middle
        assert near(pixel(page, *ring), SELECTED), pixel(page, *ring)
        assert not near(pixel(page, *(off - np.array([22.0, 0.0]))), SELECTED)
        # the service's timings and the round trip are shown
        timings = page.inner_text("#timings")
        assert "inference" in timings and "round trip" in timings
        assert page.evaluate("() => mmitfDemo.roundTripMs") > 0
        if out := os.environ.get("MMITF_DEMO_SCREENSHOT"):
            page.screenshot(path=out, full_page=True)
        assert problems == []


def test_on_a_phone_the_page_fits_and_a_tap_places_an_object(browser, service) -> None:  # type: ignore[no-untyped-def]
    phone = {
        "viewport": {"width": 390, "height": 844},
        "device_scale_factor": 3,
        "is_mobile": True,
        "has_touch": True,
        "user_agent": "Mozilla/5.0 (Linux; Android 14; Pixel 8) AppleWebKit/537.36 (KHTML, like "
        "Gecko) Chrome/156.0.0.0 Mobile Safari/537.36",
    }
    with open_page(browser, f"{service}/demo", **phone) as (page, problems):
        page.tap("#start")
        wait(page, "() => mmitfDemo.answers >= 3")
        layout = page.evaluate(
            "() => { const v = document.getElementById('view').getBoundingClientRect(); "
            "const p = document.getElementById('panel').getBoundingClientRect(); "
            "return {width: v.width, right: v.right, bottom: v.bottom, panel: p.top, "
            "scroll: document.scrollingElement.scrollWidth}; }"
        )
        assert layout["scroll"] <= 390  # nothing wider than the screen
        assert layout["width"] >= 300 and layout["right"] <= 390
        assert layout["panel"] >= layout["bottom"]  # one column: the panel below the picture
        page.touchscreen.tap(*to_client(page, 320, 400))
        placed = page.evaluate("() => mmitfDemo.objects")
        assert len(placed) == 1 and placed[0]["label"] == "object 1"
        assert np.allclose(placed[0]["centroid"], [320, 400], atol=2.5)
        wait(page, "() => mmitfDemo.prediction && mmitfDemo.prediction.objects.length === 1")
        assert problems == []


def test_with_api_keys_the_page_asks_for_one_and_streams_with_it(browser, tmp_path) -> None:  # type: ignore[no-untyped-def]
    with running_service(tmp_path, MMITF_API_KEYS="demo-key-1") as (_, port):
        url = f"http://localhost:{port}"
        assert httpx.get(f"{url}/demo").status_code == 200  # the page itself needs no key
        assert httpx.get(f"{url}/info").status_code == 401
        with open_page(browser, f"{url}/demo") as (page, _):
            wait(page, "() => mmitfDemo.status === 'key'")  # GET /info: 401
            page.click("#start")
            wait(page, "() => mmitfDemo.closes.some(([code]) => code === 1008)")
            assert page.evaluate("() => mmitfDemo.status") == "key"
            assert "1008" in page.inner_text("#status")
            assert page.evaluate("() => mmitfDemo.answers") == 0
            page.fill("#key", "demo-key-1")
            page.press("#key", "Enter")
            wait(page, "() => mmitfDemo.answers >= 3")
            assert page.evaluate("() => mmitfDemo.status") == "live"


def test_the_page_reconnects_when_the_service_restarts(browser, tmp_path) -> None:  # type: ignore[no-untyped-def]
    port = free_port()
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    with contextlib.ExitStack() as stack:
        proc, _ = stack.enter_context(running_service(first, port=port, MMITF_DRAIN_S="2"))
        page, _ = stack.enter_context(open_page(browser, f"http://localhost:{port}/demo"))
        page.click("#start")
        wait(page, "() => mmitfDemo.answers >= 3")
        proc.terminate()  # a drain: streams are closed with 1001 (going away)
        proc.wait(30)
        wait(page, "() => !mmitfDemo.connected")
        with running_service(second, port=port):
            before = page.evaluate("() => mmitfDemo.answers")
            wait(page, f"() => mmitfDemo.connected && mmitfDemo.answers >= {before + 3}")
        closes = page.evaluate("() => mmitfDemo.closes")
        assert closes[0][0] == 1001, closes
