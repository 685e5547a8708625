"""Benchmark: how fast the browser UI starts and recolours.

Run on demand (``python -m tests.benchmarks.ui``; ``--update-docs`` writes the table
between docs/performance.md's ``bench:ui`` markers). Needs Debian's chromium (``make test``
installs it), driven headless by Playwright with the flags of tests/test_browser.py.

1. ``robomill ui`` as a subprocess on the bundled sample (free port, fresh output folder):
   time from launching the command to the URL printed, to the page connected with its
   GUI usable (the "Load" button visible), to the sample's measured part shown (the
   default world's cut simulated and measured in the background) and to its diagnosis
   against the sample model ("Status ready").
   Goal: usable in under 5 s. The browser is started beforehand (it is not robomill's).
2. A cloud of 1e5 points on the xiong blade coloured by a signed error: after a change of
   the errors (all undercut to all gouge), the new colours on the server (the table
   lookup); until the page has applied them (a text sent right after them appears); and
   until screenshots of the middle of the view, taken one after the other, show the new
   colours (an upper bound: it includes up to one screenshot's time). Goal: under 1 s.
   (viser's ``get_render`` round trip stalled after scene updates in headless chromium,
   so the page's own pixels are read instead.)
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.readme import update_docs

ROOT = Path(__file__).resolve().parents[2]
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]


def _chromium() -> str:
    for p in ("/usr/lib/chromium/chromium", "/usr/bin/chromium"):
        if os.access(p, os.X_OK):
            return p
    sys.exit("Debian's chromium is needed: sudo apt-get install -y chromium")


def _launch(browser, timeout: float = 300.0) -> dict:
    """Start ``robomill ui`` and time it in a new page; returns the times in s."""
    exe = Path(sys.executable).parent / "robomill"
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [str(exe), "ui", "--port", "0", "-o", out],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            cwd=ROOT,
        )
        try:
            url = None
            for line in proc.stdout:
                m = re.search(r"robomill ui: (http://\S+)", line)
                if m:
                    url = m.group(1)
                    break
            if url is None:
                raise RuntimeError("robomill ui printed no URL")
            t_url = time.perf_counter() - t0
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(url)
            page.get_by_text("Connected").first.wait_for(timeout=timeout * 1000)
            page.get_by_role("button", name="Load").wait_for(timeout=timeout * 1000)
            t_usable = time.perf_counter() - t0
            # Measured: the status moves on to the model (or is done, without one).
            page.get_by_text(
                re.compile(r"Status (ready|working: (reading the model|diagnosing))")
            ).wait_for(timeout=timeout * 1000)
            t_measured = time.perf_counter() - t0
            page.get_by_text("Status ready").wait_for(timeout=timeout * 1000)
            t_ready = time.perf_counter() - t0
            page.close()
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    return {"url": t_url, "usable": t_usable, "measured": t_measured, "ready": t_ready}


def _recolour(browser, n: int, runs: int) -> dict:
    """Times (s) of recolouring an n-point cloud: server side, and until the page shows it
    (screenshots of the middle of the view, polled, until the colours have flipped)."""
    from web.app import SAMPLES, RobomillUI
    from web.colors import diverging_rgb
    from web.state import Workspace

    with tempfile.TemporaryDirectory() as out:
        ws = Workspace([SAMPLES], out, background=False)
        ui = RobomillUI(ws, port=0)
        try:
            ws.load(part="samples/xiong2020-blade/part.toml", cell="samples/cells/kr210-flank.toml")
            if ws.error:
                raise RuntimeError(ws.error)
            rng = np.random.default_rng(2026)
            (u0, u1), (v0, v1) = ws.part.surface.domain
            uv = np.column_stack([rng.uniform(u0, u1, n), rng.uniform(v0, v1, n)])
            plus = np.full(n, 0.2) + rng.normal(0, 0.01, n)
            view = ui.view
            for layer in ("map", "design", "path", "robot", "frames", "regions"):
                view.set_layer(layer, False)
            view.limit, view.exaggeration = 0.25, 1.0
            view.show_points(uv, plus)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(ui.url)
            page.get_by_text("Connected").first.wait_for(timeout=60_000)
            page.add_style_tag(content=".mantine-Notifications-root { display: none; }")
            clip = {"x": 560, "y": 410, "width": 240, "height": 80}  # the middle of the blade
            _until(page, clip, +1.0, 60.0)  # the cloud is there, red
            # A text sent right after the colours: the page shows it once it has applied
            # every message before it (one queue, in order).
            token = ui.server.gui.add_markdown("")
            t_colour, t_applied, t_shown, t_shot = [], [], [], []
            sign = -1.0
            for i in range(runs):
                t0 = time.perf_counter()
                rgb = diverging_rgb(sign * plus, view.limit)
                t_colour.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                view.recolour(rgb)
                token.content = f"recoloured {i}"
                page.get_by_text(f"recoloured {i}").wait_for(timeout=30_000)
                t_applied.append(time.perf_counter() - t0)
                shots = _until(page, clip, sign, 30.0)
                t_shown.append(time.perf_counter() - t0)
                t_shot.append((t_shown[-1] - t_applied[-1]) / shots)
                sign = -sign
            page.close()
        finally:
            ui.stop()
    return {
        "colour": float(np.median(t_colour)),
        "applied": float(np.median(t_applied)),
        "shown": float(np.median(t_shown)),
        "screenshot": float(np.median(t_shot)),
    }


def _until(page, clip: dict, sign: float, timeout: float) -> int:
    """Take screenshots of ``clip`` until undercut red (sign > 0) or gouge blue dominates;
    returns how many it took."""
    from io import BytesIO

    from PIL import Image

    deadline = time.perf_counter() + timeout
    shots = 0
    while True:
        img = np.asarray(Image.open(BytesIO(page.screenshot(clip=clip))).convert("RGB"))
        shots += 1
        img = img.astype(int)
        red = ((img[..., 0] - img[..., 2]) > 60).mean()
        blue = ((img[..., 2] - img[..., 0]) > 60).mean()
        if (red if sign > 0 else blue) > 0.3 and (blue if sign > 0 else red) < 0.02:
            return shots
        if time.perf_counter() > deadline:
            page.screenshot(path="/tmp/proto/bench_fail.png")
            raise RuntimeError(f"the page never showed the new colours ({red=:.2f}, {blue=:.2f})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="launches of robomill ui (best kept)")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--recolours", type=int, default=5, help="recolours (median kept)")
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args(argv)

    from playwright.sync_api import sync_playwright

    exe = _chromium()
    version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.strip()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=FLAGS)
        launches = [_launch(browser) for _ in range(args.runs)]
        rec = _recolour(browser, args.points, args.recolours)
        browser.close()
    best = {k: min(r[k] for r in launches) for k in launches[0]}
    from web.app import default_files

    m = default_files()["model"]
    model = f"samples/models/{m.name}" if m else "no model (none in samples/models)"
    goal_usable = "yes" if best["usable"] < 5 else "no"
    goal_rec = "yes" if rec["shown"] < 1 else "no"
    lines = [
        f"Measured on {platform.machine()} ({os.cpu_count()} cores), Python "
        f"{platform.python_version()}, {time.strftime('%Y-%m-%d')}; {version}, headless, "
        "WebGL in software (SwiftShader); launches: best of "
        f"{args.runs}, recolours: median of {args.recolours}.",
        "",
        "| step | time (s) | goal | met |",
        "|---|---:|---|---|",
        f"| `robomill ui` launched -> URL printed | {best['url']:.2f} | | |",
        f"| -> page connected, GUI usable | {best['usable']:.2f} | < 5 s | {goal_usable} |",
        f"| -> sample measured and shown (world cut simulated in the background) | "
        f"{best['measured']:.2f} | | |",
        f"| -> and diagnosed against {model} | {best['ready']:.2f} | | |",
        f"| {args.points:,} points: new colours on the server | {rec['colour']:.3f} | | |",
        f"| {args.points:,} points: change -> applied by the page (a text sent after it "
        f"shows) | {rec['applied']:.3f} | | |",
        f"| {args.points:,} points: change -> new colours seen in a screenshot | "
        f"{rec['shown']:.3f} | < 1 s | {goal_rec} |",
        f"| (one screenshot of the page: the resolution of the line above) | "
        f"{rec['screenshot']:.3f} | | |",
    ]
    table = "\n".join(lines)
    print(table)
    if args.update_docs:
        update_docs("ui", table)


if __name__ == "__main__":
    main()
