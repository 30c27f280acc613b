"""The one-page HTML report (``harvester report --html``, ``evaluate --out DIR``'s
index.html): built from a small database with pictures, checked as text (escaping, no
external address, placeholders, balanced HTML5) and opened in a real headless Chromium over
the DevTools protocol (no request but the file and data: URIs, no error, every picture
decoded).

``HARVESTER_REPORT_SCREENSHOT=docs/report.png`` makes the browser test save its
screenshot there (1200x1400)."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from harvester.app.cli import main
from harvester.app.evaluation.harvest import AttemptResult, aggregate
from harvester.app.html_report import report_page, write_evaluation
from harvester.app.report import compute, load
from harvester.perception.roi import layer_from_blocks
from harvester.planning.separation import plan_separation
from harvester.records import AttemptImage, AttemptStore, FailureReason, Outcome
from states.align import plan_record

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists()
                                        else None)
S, F = Outcome.SUCCESS, Outcome.FAILURE
LO, HI = np.array([0.0, 0.40, 0.30]), np.array([0.03, 0.43, 0.34])
SCRIPT = "<script>alert('x')</script>"


def frame(seed: int, width: int = 640, height: int = 360) -> np.ndarray:
    """A camera-like RGB frame: leaves, berries, the target box and its occupied blocks."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = (46, 92, 40)
    for _ in range(40):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(img, c, int(rng.integers(15, 50)), (60, int(rng.integers(100, 150)), 50), -1)
    x, y = width // 2, height // 2
    for dx, dy in ((0, 0), (-70, 10), (60, -50), (-30, 80)):
        cv2.ellipse(img, (x + dx, y + dy), (26, 34), 0, 0, 360, (200, 30, 40), -1)
    for i, j in ((-1, 0), (1, -1), (0, 1)):  # occupied RoI blocks
        cv2.rectangle(img, (x - 30 + 60 * i, y - 40 + 80 * j), (x + 30 + 60 * i, y + 40 + 80 * j),
                      (250, 200, 0), 2)
    cv2.rectangle(img, (x - 30, y - 40), (x + 30, y + 40), (255, 255, 255), 3)
    return img


def attempt_image(attempt_id: int, seed: int) -> AttemptImage:
    """An AttemptImage made here (tiny JPEGs), independent of the store."""
    rgb = frame(seed)
    jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1])[1].tobytes()
    thumb = cv2.imencode(".jpg", cv2.resize(rgb, (240, 135))[:, :, ::-1])[1].tobytes()
    return AttemptImage(attempt_id, "aligned", rgb.shape[1], rgb.shape[0], jpeg, thumb)


@pytest.fixture
def db(tmp_path):
    """Four finished attempts: a success with plan and picture, a central failure whose
    stage detail holds a script, a failure before manipulation (no box, no picture), a top
    failure with a picture but no plan; and one interrupted attempt."""
    layers = [frozenset({"C_C", "L_C"}), frozenset(), frozenset({"R_C"}),
              frozenset({"L_R", "C_R"})]
    occ = np.stack([layer_from_blocks(x) for x in layers])
    target = {"centre": (LO + HI) / 2, "box": [LO, HI]}
    path = tmp_path / "harvest.db"
    with AttemptStore(path) as store:
        run = store.start_run("sim:murano:1", "paper")
        a = store.start_attempt(run, 0, target, occ)
        store.set_plan(a, plan_record(plan_separation(layers, LO, HI)))
        for stage, n in (("bottom", 2), ("central", 1), ("top", 2)):
            store.record_stage(a, stage, S, n)
        store.finish_attempt(a, S, manipulation_time_s=9.5)
        store.save_image(a, "aligned", frame(1))
        b = store.start_attempt(run, 1, target, occ)
        store.set_plan(b, plan_record(plan_separation(layers, LO, HI)))
        store.record_stage(b, "bottom", S, 2)
        store.record_stage(b, "central", F, 1, {"note": SCRIPT})
        store.finish_attempt(b, F, FailureReason.OBSTACLE_CAPTURED, "central", 6.0)
        store.save_image(b, "aligned", frame(2))
        c = store.start_attempt(run, 2, {"centre": [0.0, 0.4, 0.3]}, None)
        store.finish_attempt(c, F, FailureReason.LOCALISATION, "before", 1.0)
        d = store.start_attempt(run, 3, target, occ)
        store.record_stage(d, "top", F, 2)
        store.finish_attempt(d, F, FailureReason.FINGERS_NOT_CLOSED, "top", 7.0)
        store.save_image(d, "aligned", frame(3))
        e = store.start_attempt(run, 4, target, occ)
        store.finish_attempt(e, Outcome.INTERRUPTED, FailureReason.INTERRUPTED, "central")
    return path


VOID = {"meta", "img", "br", "hr", "link", "input", "source", "wbr", "col", "area"}


class _Checker(HTMLParser):
    """Balanced tags, unique ids, and every link and picture address collected."""

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.ids: list[str] = []
        self.urls: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.append(a["id"])
        self.urls += [v for k, v in attrs if k in ("src", "href") and v is not None]
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack.pop() != tag:
            self.errors.append(f"unbalanced </{tag}>")


def _check_html(text: str) -> _Checker:
    assert text.startswith("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>")
    checker = _Checker()
    checker.feed(text)
    checker.close()
    assert checker.errors == [] and checker.stack == []
    assert len(checker.ids) == len(set(checker.ids))
    for url in checker.urls:  # in-page anchors, data: pictures, files beside the page
        assert url.startswith(("#", "data:image/", "attempts/")), url[:60]
        if url.startswith("#"):
            assert url[1:] in checker.ids, url
    return checker


def test_page_escapes_has_no_address_and_shows_placeholders(db):
    records = load(db)
    images = {1: attempt_image(1, 1), 2: attempt_image(2, 2)}  # none for 3 and 4
    text = report_page(compute(records), records, images, "report of <b>x</b>",
                       plot=lambda r: None if r.id != 1 else _png_of(r))
    _check_html(text)
    assert "http://" not in text and "https://" not in text and "<script" not in text.lower()
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;" in text
    assert "report of &lt;b&gt;x&lt;/b&gt;" in text
    assert text.count("no camera frame at alignment") == 3  # attempts 3, 4, 5 (interrupted)
    assert text.count("no planned path") == 4
    assert "id='table1'" in text and "id='table2'" in text and "id='chart'" in text
    assert "failure in central layers: <b>obstacle_captured</b> [paper central.3]" in text
    assert "failure before manipulation: <b>localisation</b> [paper before.2]" in text
    # the rates table carries the intervals: bottom, attempts 1 and 2 (4 has no bottom
    # stage record: it did not reach the stage, so it has no result there)
    assert "<td>2 / 2</td><td>100.0 %</td><td>34.2-100.0 %</td>" in text
    assert "4 finished attempts in 1 run (1 interrupted: not counted)" in text
    assert text.isascii()


def _png_of(record):
    from harvester.app.plot import attempt_png

    return attempt_png(record)


def test_report_cli_writes_the_page(db, tmp_path, capsys):
    out = tmp_path / "page" / "report.html"
    assert main(["report", "--db", str(db), "--html", str(out)]) == 0
    assert f"report page: {out}" in capsys.readouterr().out
    text = out.read_text()
    checker = _check_html(text)
    assert sum(u.startswith("data:image/jpeg") for u in checker.urls) >= 6  # thumbs, views
    assert "&lt;script&gt;" in text and "http" not in text


def _results(db) -> dict[str, list[AttemptResult]]:
    with AttemptStore(db, readonly=True) as store:
        records = [r for r in store.attempts() if r.outcome in (S, F)]
        pictures = {r.id: store.image(r.id) for r in records}
    out = {}
    for policy in ("paper", "none"):
        out[policy] = [
            AttemptResult(seed=7, policy=policy, success=r.outcome is S,
                          failure_reason=r.failure_reason, failure_stage=r.failure_stage,
                          obstacles={s: r.stages[s].obstacles if s in r.stages else 0
                                     for s in ("bottom", "central", "top")},
                          stage_success={s: v.outcome is S for s, v in r.stages.items()},
                          manipulation_time_s=r.manipulation_time_s or 0.0, damaged=0,
                          record=r, image=pictures[r.id])
            for r in records
        ]
    return out


def test_evaluation_page_links_its_larger_views(db, tmp_path):
    attempts = _results(db)
    figures = {p: aggregate(a) for p, a in attempts.items()}
    assert "record" not in attempts["paper"][0].saved()
    page = write_evaluation(tmp_path, "murano", [7], figures, attempts)
    text = page.read_text()
    checker = _check_html(text)
    files = [u for u in checker.urls if u.startswith("attempts/")]
    assert len(files) == 2 * (3 + 3)  # per policy: 3 camera frames, 3 path plots (1, 2, 4)
    assert all((tmp_path / u).is_file() for u in files)
    assert "paper (field)" in text and "<td>45.6 %</td>" in text and "none: count" in text
    assert len(text) < 400_000  # thumbnails only in the page


def test_an_evaluation_card_shows_the_grade_and_what_the_controller_recorded(db, tmp_path):
    import dataclasses

    attempts = _results(db)
    clean = next(a for a in attempts["none"] if a.success)
    regraded = dataclasses.replace(clean, success=False, failure_reason="obstacle_cut",
                                   failure_stage="central")
    attempts = {"none": [regraded]}
    page = write_evaluation(tmp_path, "murano", [7], {"none": aggregate([regraded])}, attempts)
    text = page.read_text()
    assert "obstacle_cut" in text and "the controller recorded success" in text
    assert "attempts graded from the ground truth" in text


# --------------------------------------------------------------------------------------
# A real browser
# --------------------------------------------------------------------------------------


class DevTools:
    """Chromium's DevTools protocol over a websocket on 127.0.0.1: calls and the events
    seen meanwhile."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, timeout: float = 15, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, end - time.monotonic())))
            if msg.get("id") == self.next_id:
                assert "error" not in msg, msg
                return msg["result"]
            if "method" in msg:
                self.events.append(msg)

    def wait_for(self, method: str, timeout: float = 15) -> dict:
        end = time.monotonic() + timeout
        while not any(e["method"] == method for e in self.events):
            msg = json.loads(self.ws.recv(timeout=max(0.1, end - time.monotonic())))
            if "method" in msg:
                self.events.append(msg)
        return next(e for e in self.events if e["method"] == method)


def _browser(tmp: Path) -> tuple[subprocess.Popen, int]:
    profile = tmp / "profile"
    proc = subprocess.Popen(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--remote-debugging-address=127.0.0.1",
         "--remote-debugging-port=0", f"--user-data-dir={profile}", "--window-size=1200,1400",
         "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    port_file = profile / "DevToolsActivePort"
    end = time.monotonic() + 20
    while time.monotonic() < end:
        if port_file.exists() and port_file.read_text().strip():
            return proc, int(port_file.read_text().split()[0])
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("chromium did not open its DevTools port")


CHECKS = """(async () => {
  await Promise.all([...document.images].map(i => i.decode().catch(() => null)));
  const ok = i => !!i && i.complete && i.naturalWidth > 0;
  const thumbs = [...document.querySelectorAll('img.thumb')];
  return {
    chart: ok(document.getElementById('chart')),
    table1: document.querySelectorAll('#table1 tr').length,
    table2: document.querySelectorAll('#table2 tr').length,
    thumbs: thumbs.length, thumbsDecoded: thumbs.filter(ok).length,
    images: document.images.length,
    broken: [...document.images].filter(i => !ok(i)).length,
    placeholders: document.querySelectorAll('.placeholder').length,
  };
})()"""


# The first "larger view" link opens its in-page overlay (CSS :target, no script).
LIGHTBOX = """(() => {
  const link = document.querySelector('a[title="larger view"]');
  const box = document.getElementById(link.getAttribute('href').slice(1));
  const before = getComputedStyle(box).display;
  link.click();
  const img = box.querySelector('img');
  const shown = img.getBoundingClientRect().width;
  return [before, getComputedStyle(box).display, img.naturalWidth, shown];
})()"""


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (make browser-deps)")
def test_page_in_a_real_browser(db, tmp_path, monkeypatch):
    from websockets.sync.client import connect

    save_to = os.environ.get("HARVESTER_REPORT_SCREENSHOT")
    save_to = None if not save_to else Path(save_to).resolve()
    page = tmp_path / "report.html"
    monkeypatch.chdir(db.parent)  # the page's title names the database as given
    assert main(["report", "--db", db.name, "--html", str(page)]) == 0
    url = page.resolve().as_uri()
    tmp = Path(tempfile.mkdtemp(prefix="harvester-chromium-"))
    proc, port = _browser(tmp)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            targets = json.load(r)
        target = next(t for t in targets if t["type"] == "page")
        assert target["webSocketDebuggerUrl"].startswith(f"ws://127.0.0.1:{port}/")
        with connect(target["webSocketDebuggerUrl"], max_size=None, open_timeout=10) as ws:
            cdp = DevTools(ws)
            for domain in ("Page", "Runtime", "Log", "Network"):
                cdp.call(f"{domain}.enable")
            cdp.call("Emulation.setDeviceMetricsOverride", width=1200, height=1400,
                     deviceScaleFactor=1, mobile=False)
            cdp.call("Page.navigate", url=url)
            cdp.wait_for("Page.loadEventFired")
            found = cdp.call("Runtime.evaluate", expression=CHECKS, awaitPromise=True,
                             returnByValue=True)["result"]["value"]
            shot = cdp.call("Page.captureScreenshot", format="png")["data"]
            lightbox = cdp.call("Runtime.evaluate", expression=LIGHTBOX,
                                returnByValue=True)["result"]["value"]
            cdp.call("Runtime.evaluate", expression="0")  # collect the events still queued
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    events = cdp.events
    assert [e for e in events if e["method"] == "Runtime.exceptionThrown"] == []
    assert [e["params"] for e in events if e["method"] == "Runtime.consoleAPICalled"
            and e["params"]["type"] == "error"] == []
    assert [e["params"]["entry"] for e in events if e["method"] == "Log.entryAdded"
            and e["params"]["entry"]["level"] == "error"] == []
    requested = [e["params"]["request"]["url"] for e in events
                 if e["method"] == "Network.requestWillBeSent"]
    assert url in requested
    assert [u for u in requested if u != url and not u.startswith("data:")] == []
    assert found["chart"] and found["table1"] == 6 and found["table2"] >= 4
    assert found["thumbs"] >= 4 and found["thumbsDecoded"] == found["thumbs"]
    # attempts 3 and 5 have no camera frame, 3 no target box to draw a path plot of
    assert found["broken"] == 0 and found["placeholders"] == 3
    assert lightbox[:2] == ["none", "flex"] and lightbox[2] > 240 and lightbox[3] > 240
    png = base64.b64decode(shot)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    if save_to is not None:  # in 256 colours: a small file
        from PIL import Image

        Image.open(io.BytesIO(png)).convert("RGB").quantize(256).save(save_to, optimize=True)
