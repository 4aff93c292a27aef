"""The live page of ``gesture-jax serve`` in a real headless Chromium (skipped where
``/usr/bin/chromium`` is absent): a chosen WAV file streams to the server, the skeleton is
drawn, and the frames the page received equal offline generation of that file."""

from __future__ import annotations

import base64
import functools
import http.server
import io
import logging
import threading
import time

import matplotlib.image
import numpy as np
import soundfile
from browser import PIXELS, DevTools, needs_chromium
from helpers import assert_within, running

from gesture_jax import audio, generate, serve, streaming, synthetic

SR = 16000


def _wait(browser: DevTools, expression: str, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not browser.evaluate(expression):
        assert time.monotonic() < deadline, f"timed out waiting for {expression}"
        time.sleep(0.1)


@needs_chromium
def test_page_streams_a_wav_and_draws_offline_frames(trained_proposed, tmp_path, browser, caplog):
    signal, _ = synthetic.utterance(np.random.default_rng(11), 3.0, sr=SR)
    wav = tmp_path / "speech.wav"
    soundfile.write(wav, signal, SR, subtype="PCM_16")
    server = serve.GestureServer(trained_proposed[0], limits=serve.Limits(max_connections=2))
    server.warmup()  # the programs of 2 connections' pushes, not of 32
    with running(server) as url:
        page = "http" + url[2:] + "/"
        for domain in ("Page", "Runtime", "Log", "DOM"):
            browser.call(f"{domain}.enable")
        browser.call("Page.navigate", url=page)
        _wait(browser, "document.readyState === 'complete' && !!window.live", 20)
        root = browser.call("DOM.getDocument")["root"]["nodeId"]
        node = browser.call("DOM.querySelector", nodeId=root, selector="#file")["nodeId"]
        browser.call("DOM.setFileInputFiles", files=[str(wav)], nodeId=node)  # fires "change"
        _wait(browser, "live.done || !!live.error", 120)
        assert browser.evaluate("live.error") is None
        frames = browser.evaluate("live.frames.map((f) => Array.from(f))")
        _wait(browser, "live.drawn > 0", 10)
        dark, _ = browser.evaluate(PIXELS)[0]
        shot = browser.call("Page.captureScreenshot", format="png")["data"]
        errors = browser.console_errors()
        # a page of another site (here another local origin) cannot use the server from the
        # same browser
        (tmp_path / "other.html").write_text("<p>another site</p>")
        handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=tmp_path)
        other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=other.serve_forever, daemon=True).start()
        caplog.set_level(logging.INFO, logger="gesture_jax.serve")
        browser.call("Page.navigate", url=f"http://127.0.0.1:{other.server_port}/other.html")
        _wait(browser, "document.readyState === 'complete'", 10)
        cross = browser.evaluate(
            f"""new Promise((done) => {{
              const ws = new WebSocket("{url}/");
              ws.onopen = () => done("open");
              ws.onclose = (e) => done("closed " + e.code);
            }})""",
            await_promise=True,
        )
        other.shutdown()
    assert cross == "closed 1006"  # the handshake was refused (HTTP 403): by the Origin check
    origin = f"http://127.0.0.1:{other.server_port}"
    assert any(origin in r.getMessage() and "refused" in r.getMessage() for r in caplog.records)
    read, sr = audio.read_audio(wav)
    gen = generate.Generator(trained_proposed[1], 0)
    expected = gen(read, sr)
    got = np.asarray(frames, np.float32).reshape(expected.shape)
    assert_within(got, expected, streaming.offline_difference_bound(gen, read, sr))
    assert dark > 200  # the bones were drawn on the canvas
    picture = matplotlib.image.imread(io.BytesIO(base64.b64decode(shot)), format="png")
    assert picture[..., :3].std() > 0.01  # the screenshot is not blank
    assert not errors
