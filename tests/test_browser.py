"""The browser view in a real headless browser (Debian's chromium driven by Playwright): the page
loads from the live session, connects to its WebSocket, its drawn tip moves when the simulated
needle is inserted further, and it shows the instrument going away and coming back."""

from __future__ import annotations

import asyncio
import os

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)", allow_module_level=True)
async_api = pytest.importorskip("playwright.async_api")
pytest.importorskip("websockets")

from needleshape.interrogators import HyperionClient, HyperionSimulator
from needleshape.interrogators.scenario import Scenario, ScenarioSource
from needleshape.live import LiveSession, ShapePipeline, StreamDepth
from needleshape.live.server import ShapeServer
from needleshape.needle import example_needle

pytestmark = pytest.mark.browser
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


async def _wait_for(page, expression, timeout_s=20.0):
    await page.wait_for_function(expression, timeout=timeout_s * 1000)


def test_page_connects_and_tip_moves_with_insertion(tmp_path):
    needle = example_needle()
    source = ScenarioSource(needle, Scenario(keyframes=((0.0, 60.0),)))

    async def main():
        pipeline = ShapePipeline(needle, reference_nm=source.reference_nm)
        pipeline.warm_up(60.0)
        server = ShapeServer("127.0.0.1", 0)
        async with HyperionSimulator(source, rate_hz=500, stage_port=0) as sim:
            depth = StreamDepth(f"tcp://127.0.0.1:{sim.stage_port}")
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipeline, depth, server=server)
            task = asyncio.create_task(session.run())
            try:
                async with async_api.async_playwright() as pw:
                    browser = await pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                    page = await browser.new_page(viewport={"width": 1300, "height": 700})
                    errors = []
                    page.on("pageerror", lambda exc: errors.append(str(exc)))
                    await asyncio.sleep(0.3)
                    await page.goto(f"http://127.0.0.1:{server.port}/")
                    await _wait_for(page, "window.needleView && window.needleView.drawnTip && "
                                          "window.needleView.latest.depth_mm === 60")
                    first = await page.evaluate("window.needleView.drawnTip")
                    text_first = await page.inner_text("#tip")
                    conn = await page.inner_text("#conn")
                    live = await page.inner_text("#stale")
                    sim.set_depth(120.0)  # the stage pushes the needle 60 mm further
                    await _wait_for(page, "window.needleView.latest.depth_mm === 120 && "
                                          f"window.needleView.drawnTip.index > {first['index']} + 5")
                    await asyncio.sleep(0.2)
                    second = await page.evaluate("window.needleView.drawnTip")
                    text_second = await page.inner_text("#tip")
                    # the red tip marker is drawn where the page says the tip is
                    pixel = await page.evaluate(
                        "(() => { const [x, y] = window.needleView.drawnTip.yz;"
                        " return Array.from(document.getElementById('yz').getContext('2d')"
                        ".getImageData(Math.round(x), Math.round(y), 1, 1).data); })()")
                    await page.screenshot(path=str(tmp_path / "view.png"))
                    # the instrument goes away: the page says so, then recovers
                    sim.drop_connections(1.5)
                    await _wait_for(page, "document.getElementById('stale').textContent === 'STALE' && "
                                          "document.getElementById('conn').textContent === 'interrogator disconnected'")
                    await _wait_for(page, "document.getElementById('stale').textContent === 'live'")
                    recovered = await page.inner_text("#conn")
                    await browser.close()
            finally:
                session.stop()
                await task
        return first, second, text_first, text_second, conn, live, pixel, errors, recovered

    first, second, text_first, text_second, conn, live, pixel, errors, recovered = asyncio.run(main())
    assert errors == []
    assert conn == "interrogator connected" and live == "live" and recovered == "interrogator connected"
    z1 = float(text_first.split(",")[2])
    z2 = float(text_second.split(",")[2])
    assert 59 < z1 < 60.5 and 119 < z2 < 120.5  # the tip readout follows the depth
    # in the yz canvas z runs left to right on a fixed axis (the needle length): the tip moved right
    assert second["yz"][0] - first["yz"][0] > 100
    assert second["xz"][0] - first["xz"][0] > 100
    assert pixel[0] > 180 and pixel[1] < 90 and pixel[2] < 90 and pixel[3] == 255
    assert (tmp_path / "view.png").stat().st_size > 10_000
    assert np.isfinite([z1, z2]).all()
