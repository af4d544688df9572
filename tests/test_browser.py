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
from needleshape.live import FixedDepth, LiveSession, ShapePipeline, StreamDepth
from needleshape.live.server import ShapeServer
from needleshape.needle import example_needle

pytestmark = pytest.mark.browser
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


async def _wait_for(page, expression, timeout_s=20.0):
    # polled with page.evaluate (a DevTools call): wait_for_function evaluates a string inside the
    # page, which the page's Content-Security-Policy (no eval) forbids, as it should
    t_end = asyncio.get_running_loop().time() + timeout_s
    while not await page.evaluate(f"!!({expression})"):
        if asyncio.get_running_loop().time() > t_end:
            raise TimeoutError(f"not true after {timeout_s} s: {expression}")
        await asyncio.sleep(0.05)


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
                        "(() => { const {x, y} = window.needleView.drawnTip.yz;"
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
    assert second["yz"]["x"] - first["yz"]["x"] > 100
    assert second["xz"]["x"] - first["xz"]["x"] > 100
    assert pixel[0] > 180 and pixel[1] < 90 and pixel[2] < 90 and pixel[3] == 255
    assert (tmp_path / "view.png").stat().st_size > 10_000
    assert np.isfinite([z1, z2]).all()


class _WithRadius:
    """A shape result that carries a 95 % tip radius (what the method's error bar provides)."""

    def __init__(self, result, radius_mm):
        self._result, self.tip_radius95_mm = result, radius_mm

    def __getattr__(self, name):
        return getattr(self._result, name)


class _RadiusPipeline(ShapePipeline):
    def process(self, frame, depth, *, reconnected=False):
        shape = super().process(frame, depth, reconnected=reconnected)
        if shape is not None and shape.result is not None:
            object.__setattr__(shape, "result", _WithRadius(shape.result, 2.5))
        return shape


FOREIGN_PAGE = """<!DOCTYPE html><html><body><script>
window.verdict = {opened: false, closed: false, tokenRead: null, sent: false};
const ws = new WebSocket("ws://127.0.0.1:%(port)d/shapes");
ws.onopen = () => { window.verdict.opened = true;
  ws.send(JSON.stringify({command: "capture_reference", n_samples: 10})); window.verdict.sent = true; };
ws.onclose = () => { window.verdict.closed = true; };
fetch("http://127.0.0.1:%(port)d/").then(r => r.text()).then(t => { window.verdict.tokenRead = t; })
  .catch(e => { window.verdict.tokenRead = "blocked: " + e; });
</script></body></html>"""


def test_foreign_page_cannot_command_the_real_page_can_and_the_error_bar_is_drawn(tmp_path):
    """A page served from another origin (another port on the same host) tries to connect, send a
    reference capture and read the page with its token: all refused. The real page's button
    starts a capture. The tip's 95 % radius is drawn at the tip and labelled."""
    needle = example_needle()
    source = ScenarioSource(needle, Scenario(keyframes=((0.0, 90.0),)))

    async def main():
        pipeline = _RadiusPipeline(needle, reference_nm=source.reference_nm)
        pipeline.warm_up(90.0)
        server = ShapeServer("127.0.0.1", 0)
        events = []

        async def foreign(reader, writer):
            await reader.readuntil(b"\r\n\r\n")
            body = (FOREIGN_PAGE % {"port": server.port}).encode()
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/html\r\nContent-Length: %d\r\n"
                         b"Connection: close\r\n\r\n" % len(body) + body)
            await writer.drain()
            writer.close()

        evil = await asyncio.start_server(foreign, "127.0.0.1", 0)
        evil_port = evil.sockets[0].getsockname()[1]
        async with HyperionSimulator(source, rate_hz=500) as sim:
            session = LiveSession(lambda: HyperionClient("127.0.0.1", sim.port), pipeline, FixedDepth(90.0),
                                  server=server, on_event=lambda kind, detail: events.append(kind))
            task = asyncio.create_task(session.run())
            try:
                async with async_api.async_playwright() as pw:
                    browser = await pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                    bad = await browser.new_page()
                    await asyncio.sleep(0.3)
                    await bad.goto(f"http://127.0.0.1:{evil_port}/")
                    await _wait_for(bad, "window.verdict.closed && window.verdict.tokenRead !== null")
                    verdict = await bad.evaluate("window.verdict")
                    await asyncio.sleep(0.3)
                    capturing_after_foreign = pipeline.capturing or "capture_reference" in events
                    page = await browser.new_page(viewport={"width": 1300, "height": 700})
                    errors = []
                    page.on("pageerror", lambda exc: errors.append(str(exc)))
                    await page.goto(f"http://127.0.0.1:{server.port}/")
                    await _wait_for(page, "window.needleView && window.needleView.drawnTip && "
                                          "window.needleView.drawnTip.yz.radiusPx !== null")
                    drawn = await page.evaluate("window.needleView.drawnTip")
                    radius_text = await page.inner_text("#radius")
                    # a pixel on the drawn circle, right of the tip, is the circle's colour
                    ring = await page.evaluate(
                        "(() => { const t = window.needleView.drawnTip.yz; const ctx = document.getElementById('yz')"
                        ".getContext('2d'); let best = 0; for (let dx = -2; dx <= 2; dx++) {"
                        " const d = ctx.getImageData(Math.round(t.x + t.radiusPx[0] + dx), Math.round(t.y), 1, 1).data;"
                        " if (d[2] > 150 && d[0] < 80) best = 1; } return best; })()")
                    await page.screenshot(path=str(tmp_path / "radius.png"))
                    await page.click("#capture")
                    await _wait_for(page, "window.needleView.reply && window.needleView.reply.type === 'reply'")
                    reply = await page.inner_text("#reply")
                    await _wait_for(page, "document.getElementById('ref').textContent.includes('capturing') || "
                                          "document.getElementById('ref').textContent.includes('ready')")
                    await browser.close()
            finally:
                session.stop()
                await task
                evil.close()
        return verdict, capturing_after_foreign, events, drawn, radius_text, ring, reply, errors, server

    verdict, capturing_after_foreign, events, drawn, radius_text, ring, reply, errors, server = asyncio.run(main())
    assert verdict["opened"] is False and verdict["sent"] is False and verdict["closed"] is True
    assert verdict["tokenRead"].startswith("blocked")  # the same-origin policy: no token for a foreign page
    assert capturing_after_foreign is False and server.refused["origin"] >= 1
    assert errors == []
    assert radius_text == "2.50" and ring == 1
    # the circle is 2.5 mm in the plot's own scales (y: +-yMax over the canvas height)
    assert drawn["yz"]["radiusPx"][0] > 1 and drawn["yz"]["radiusPx"][1] > 1
    assert reply == "capture_reference: ok" and "capture_reference" in events
