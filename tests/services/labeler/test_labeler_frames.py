"""The labelling page shows a proposal in its frame: the store keeps crops and masks, the full frame comes from
a recording given to the page; a real click in headless Chromium opens it."""

from __future__ import annotations

import json
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from fixtures.recording import make_recording

from common.masks import rle_decode
from common.recording import FrameLookup, RecordingError, iter_messages
from services.labeler.core import Labeler, LabelerSettings
from services.labeler.features import static_feature_fn
from services.labeler.web import MASK_RGB, LabelerWeb
from synth.proposals import fake_projection

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("lab") / "run.mcap", n_frames=2)


@pytest.fixture
def labeler(tmp_path, recording):
    crop = next(iter_messages(recording, ["**/proposals"])).decode().proposals[0].rgb_crop.shape[0]
    feats = static_feature_fn(fake_projection(8, 7, crop), "fake-v1", (8, 8))
    lab = Labeler(tmp_path / "store", LabelerSettings(durability="normal"), feature_fn=feats)
    for m in iter_messages(recording, ["**/proposals"]):
        lab.ingest(m.decode())
    yield lab
    lab.close()


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_frame_in_context_from_a_recording(labeler, recording):
    frames = {(f.camera_id, f.seq): f for f in (m.decode() for m in iter_messages(recording, ["**/frame"]))}
    web = LabelerWeb(labeler, "127.0.0.1", 0, FrameLookup([recording])).start()
    try:
        meta = json.loads(_get(web.url + "api/meta")[1])
        assert meta["frames"] == "recording"
        rec = labeler.store.get_by_row(1)
        status, body = _get(web.url + "api/frame/1.png")
        assert status == 200
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        frame = frames[(rec.camera_id, rec.seq)]
        assert img.shape == frame.color.shape
        mask = rle_decode(labeler.store.mask(rec)).astype(bool)
        inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        want = 0.5 * frame.color[inner].astype(np.float32) + 0.5 * np.array(MASK_RGB, np.float32)
        assert np.abs(img[inner].astype(np.float32) - want).max() <= 1.0  # the mask, blended in
        far = ~cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        x0, y0, x1, y1 = rec.box
        far[max(y0 - 2, 0) : y1 + 2, max(x0 - 2, 0) : x1 + 2] = False  # and the box outline
        assert np.array_equal(img[far], frame.color[far])  # the rest of the frame untouched
        assert _get(web.url + "api/frame/999.png")[0] in (400, 404)
        assert _get(web.url + "api/frame/abc.png")[0] == 400
    finally:
        web.stop()


def test_without_a_recording_the_page_says_where_frames_come_from(labeler):
    web = LabelerWeb(labeler, "127.0.0.1", 0).start()
    try:
        assert json.loads(_get(web.url + "api/meta")[1])["frames"] == "none"
        status, body = _get(web.url + "api/frame/1.png")
        assert status == 404 and "--recording" in json.loads(body)["error"]
    finally:
        web.stop()
    with pytest.raises(RecordingError, match="no such recording"):
        FrameLookup(["/nonexistent.mcap"])


@pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="Debian chromium not installed")
def test_clicking_in_frame_opens_the_frame(labeler, recording):
    from playwright.sync_api import sync_playwright

    web = LabelerWeb(labeler, "127.0.0.1", 0, FrameLookup([recording])).start()
    args = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM, args=args + ["--disable-sync", "--no-first-run"]
            )
            page = browser.new_page()
            page.set_default_timeout(30_000)
            page.goto(web.url)
            page.wait_for_selector("body[data-ready='1']")
            page.locator(".card button.ctx").first.click()
            page.wait_for_function("document.getElementById('ctximg').naturalWidth > 0")
            assert page.evaluate("document.getElementById('ctx').open")
            w = page.evaluate("document.getElementById('ctximg').naturalWidth")
            assert w == labeler.store.get_by_row(1).image_size[1]
            assert "in its frame" in page.locator("#ctxcap").text_content()
            page.locator("#ctx").click()
            assert not page.evaluate("document.getElementById('ctx').open")
            browser.close()
    finally:
        web.stop()
