"""The browser UI in a real browser: headless Debian chromium driven by Playwright.

The UI runs in this process on the bundled sample (xiong2020-blade, kr210-flank, the
default world's cut simulated and measured) with a model of one effect and the
diagnosis test double of test_web, so the server-side state can be checked after clicks.
Screenshots go to out/browser-screenshots/ (test artefacts, written as robomill writes
its outputs so that ``robomill demo -o out`` stays possible; the README's come from the real
diagnosis, not this double). ``make test`` installs Debian's chromium
(tools/setup.sh --browser); without it the tests are skipped only when not running as
root.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from tests.test_web import FakeBackend, synthetic_points

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "out" / "browser-screenshots"
FLAGS = [
    "--headless",
    "--no-sandbox",  # required as root
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",  # WebGL 2 in software: the 3-D canvas is drawn
]


def chromium_path() -> str | None:
    """Debian's chromium binary (the real one behind the /usr/bin wrapper when present)."""
    for p in ("/usr/lib/chromium/chromium", "/usr/bin/chromium"):
        if os.access(p, os.X_OK):
            return p
    return shutil.which("chromium")


# The sample's world cut is simulated before the page can show it: seconds, not a unit test.
pytestmark = pytest.mark.slow

CHROMIUM = chromium_path()
if CHROMIUM is None:
    if os.geteuid() != 0:
        pytest.skip(
            "Debian's chromium is not installed (sudo apt-get install -y chromium, or run "
            "make test as root, which installs it)",
            allow_module_level=True,
        )
    raise RuntimeError("chromium is missing although running as root: run tools/setup.sh --browser")


# Every wait follows the page's (or the server's) state; this ceiling only guards against a
# hang: on a loaded machine a refit or the sample's simulation takes minutes, not seconds.
HANG_S = 600.0
HANG_MS = HANG_S * 1000


def _wait(cond, what: str) -> None:
    """Poll the server-side ``cond`` until it holds (AssertionError after :data:`HANG_S`)."""
    deadline = time.monotonic() + HANG_S
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} after {HANG_S:.0f} s: the UI hangs")
        time.sleep(0.1)


def _status(pg, pattern: str) -> None:
    """Wait until the page's status line (``robomill · Status ...``) matches ``pattern``:
    "ready" and "stopped" show once the action is over ("working: ..." while it runs)."""
    from playwright.sync_api import expect

    line = pg.get_by_text(re.compile(r"^robomill · Status")).first
    expect(line).to_have_text(re.compile(rf"Status {pattern}"), timeout=HANG_MS)


def _refitted(pg, effect: str) -> None:
    """Wait for the end of the refit that adding ``effect`` started: its "Remove" button
    (the status reads "ready" until the click is handled), then the status."""
    stopped = pg.get_by_text(re.compile(r"^robomill · Status stopped"))
    pg.get_by_role("button", name=f"Remove {effect}").or_(stopped).first.wait_for(timeout=HANG_MS)
    _status(pg, "(ready|stopped)")


def _settled(pg, ceiling: float = 60.0) -> bytes:
    """A screenshot of the page once it has stopped changing (two alike in a row, 0.2 s
    apart): the software renderer has finished its frames. After ``ceiling`` s, the last."""
    deadline = time.monotonic() + ceiling
    last = pg.screenshot()
    while True:
        pg.wait_for_timeout(200)
        now = pg.screenshot()
        if now == last or time.monotonic() > deadline:
            return now
        last = now


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(int)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from cam.part import load_part
    from metrology.points import write_points

    d = tmp_path_factory.mktemp("browser-data")
    (d / "models").mkdir()
    (d / "models" / "offset.toml").write_text('effects = ["offset"]\n')
    good = d / "measured" / "blade.csv"
    write_points(good, synthetic_points(load_part(ROOT / "samples/xiong2020-blade/part.toml")))
    lines = good.read_text().splitlines()
    lines[7] = lines[7].split(",", 2)[0] + ",surface,1,nan,2,"
    (d / "measured" / "broken.csv").write_text("\n".join(lines) + "\n")
    return d


@pytest.fixture(scope="module")
def ui(data, tmp_path_factory):
    from web.app import SAMPLES, start_ui

    backend = FakeBackend()
    app = start_ui(
        port=0,
        data_dirs=[SAMPLES, data],
        out_dir=tmp_path_factory.mktemp("browser-out"),
        model=data / "models" / "offset.toml",
        diagnosis=backend,
    )
    yield app
    app.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def requests() -> list[str]:
    """Every URL the first page asks for (HTTP requests and websockets)."""
    return []


@pytest.fixture(scope="module")
def page(browser, ui, requests):
    pg = browser.new_page(viewport={"width": 1400, "height": 900})
    pg.on("request", lambda r: requests.append(r.url))
    pg.on("websocket", lambda w: requests.append(w.url))
    pg.goto(ui.url)
    pg.get_by_text("Connected").first.wait_for(timeout=HANG_MS)
    ws = ui.workspace
    # The sample's cut is simulated and measured in the background; the page is usable
    # meanwhile (it shows the status), and the diagnosis follows.
    _status(pg, "(ready|stopped)")
    assert ws.error is None, ws.error
    assert ws.diagnosis is not None and not ws.busy
    pg.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")
    yield pg
    pg.close()


def _shot(pg, name: str) -> np.ndarray:
    """The settled page, saved as ``out/browser-screenshots/<name>.png``; its pixels."""
    from cam import atomic
    from cam.outdir import OutputFolder

    data = _settled(pg)
    with OutputFolder(SHOTS, command="test_browser"):
        atomic.write_bytes(SHOTS / f"{name}.png", data)
    return _png(data)


def _canvas(pg, ui) -> np.ndarray:
    """Pixels of the 3-D view left of the GUI panel, once the software renderer has drawn
    the part's gouges (blue pixels) or the ceiling has passed."""
    panel = pg.get_by_text("Colour bar (µm)").bounding_box()
    deadline = time.monotonic() + HANG_S
    while True:
        img = _shot(pg, "view")[:, : int(panel["x"]) - 20]
        r, b = img[..., 0], img[..., 2]
        if ((b - r) > 60).sum() > 200 or time.monotonic() > deadline:
            return img
        pg.wait_for_timeout(250)


def test_page_is_offline_and_draws_the_measured_part(page, ui, requests):
    assert requests, "no request seen"
    hosts = {urlparse(u).netloc for u in requests if u.startswith(("http", "ws"))}
    assert hosts == {f"127.0.0.1:{ui.port}"}, hosts
    assert all(
        u.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")) for u in requests
    )
    view = _canvas(page, ui)
    # Not blank: the pixels vary, and the measured points and map of the sample, whose
    # errors are gouges (about -0.39 mm), show in the blue half of the colour map.
    assert view.std() > 10
    r, b = view[..., 0], view[..., 2]
    assert ((b - r) > 60).sum() > 200, "no gouge-blue pixels in the 3-D view"
    assert ((r - b) > 60).sum() < ((b - r) > 60).sum()
    _shot(page, "part")
    # The colour bar: an image in the panel, blue at its left end and red at its right.
    bar = page.locator("img").filter(visible=True)
    boxes = [bar.nth(i).bounding_box() for i in range(bar.count())]
    box = max((bx for bx in boxes if bx), key=lambda bx: bx["width"])
    assert box["width"] > 200
    img = _png(page.screenshot(clip=box))
    row = img[int(0.45 * img.shape[0]) : int(0.6 * img.shape[0])].mean(axis=0)
    left, right = row[int(0.1 * len(row))], row[int(0.9 * len(row))]
    assert left[2] > left[0] + 50 and right[0] > right[2] + 50
    assert page.get_by_text("tolerance ±50 µm").count() == 0  # drawn in the image, not text


def test_add_the_top_candidate_refits_and_every_tab_sees_it(page, browser, ui):
    ws = ui.workspace
    top = ws.diagnosis.candidates[0].name
    rms_before = ws.diagnosis.rms
    points_before = len(ui.panels.rms_plot.figure.data[0].y)
    page.get_by_role("tab", name="Diagnose").click()
    page.get_by_role("button", name=f"Add {top}").click()
    _refitted(page, top)
    assert ws.model.effects == ("offset", top)
    _wait(lambda: len(ui.panels.rms_plot.figure.data[0].y) == points_before + 1, "new RMS")
    assert ws.diagnosis.rms < rms_before
    assert ws.effect_history[-1] == (f"+ {top}", ws.diagnosis.rms)
    page.get_by_role("button", name=f"Remove {top}").wait_for(timeout=HANG_MS)
    # Colour the part by what the model still misses.
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Map", exact=True).click()
    page.get_by_role("option", name="residual (measured - model)").click()
    _wait(lambda: ui.view.map == "residual", "residual map")
    page.get_by_role("tab", name="Diagnose").click()
    _shot(page, "diagnosis")
    # A second tab shows the same, server-side state.
    other = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        other.goto(ui.url)
        other.get_by_text("Connected").first.wait_for(timeout=HANG_MS)
        other.get_by_role("tab", name="Diagnose").click()
        other.get_by_role("button", name=f"Remove {top}").wait_for(timeout=HANG_MS)
        assert other.get_by_role("button", name=f"Add {top}").count() == 0
    finally:
        other.close()
    page.get_by_role("tab", name="Plots").click()
    page.get_by_text("Residual RMS against the effects added").first.wait_for(timeout=HANG_MS)
    _shot(page, "plots")
    page.get_by_role("tab", name="View").click()
    page.get_by_role("radio", name="Cell").or_(page.get_by_role("button", name="Cell")).click()
    _shot(page, "cell")


def test_a_bad_point_file_shows_a_message(page, ui, data):
    ws = ui.workspace
    page.get_by_role("tab", name="Files").click()
    page.get_by_label("Points", exact=True).click()
    page.get_by_role("option", name=f"{data.name}/measured/broken.csv").click()
    page.get_by_role("button", name="Load").click()
    _status(page, "stopped")  # the status read "ready" before: only the failure ends this
    assert "broken.csv:8" in ws.error and "NaN" in ws.error
    page.get_by_text("broken.csv:8").first.wait_for(timeout=HANG_MS)
    _shot(page, "bad-file")
    # The server lives on: the sample is still there to go back to.
    assert ws.part is not None and ws.program is not None


def test_a_new_user_finds_adds_and_sees_the_hidden_effect(browser, tmp_path):
    """The real diagnosis, from the page alone: the sample blade cut in the world that
    hides a 0.06 mm spindle runout from samples/models/nominal.toml. The page names the
    runout first; "Add SpindleRunout" refits, the RMS plot gains a lower point, and the
    verdict turns to no systematic residual."""
    from web.app import SAMPLES, start_ui

    app = start_ui(
        port=0,
        model=SAMPLES / "models" / "nominal.toml",
        world=SAMPLES / "worlds" / "one-hidden.toml",
        out_dir=tmp_path,
    )
    pg = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        pg.goto(app.url)
        pg.get_by_text("Connected").first.wait_for(timeout=HANG_MS)
        ws = app.workspace
        _status(pg, "(ready|stopped)")
        assert ws.error is None, ws.error
        assert ws.diagnosis is not None and not ws.busy
        d = ws.diagnosis
        assert d.candidates[0].name == "SpindleRunout", [c.name for c in d.candidates]
        pg.get_by_role("tab", name="Diagnose").click()
        pg.get_by_text("missing effect: SpindleRunout").first.wait_for(timeout=HANG_MS)
        points = len(app.panels.rms_plot.figure.data[0].y)
        pg.get_by_role("button", name="Add SpindleRunout").click()
        _refitted(pg, "SpindleRunout")
        assert "SpindleRunout" in ws.model.effects and not ws.busy, ws.error
        _wait(lambda: len(app.panels.rms_plot.figure.data[0].y) == points + 1, "new RMS")
        rms = app.panels.rms_plot.figure.data[0].y
        assert rms[-1] < 0.5 * rms[-2]  # 55 -> 17 um measured here
        assert ws.diagnosis.verdict.startswith("no systematic residual"), ws.diagnosis.verdict
        assert not ws.diagnosis.regions  # the residual map has nothing left to outline
        pg.get_by_text("no systematic residual").first.wait_for(timeout=HANG_MS)
        _shot(pg, "hidden-effect-added")
    finally:
        pg.close()
        app.stop()
