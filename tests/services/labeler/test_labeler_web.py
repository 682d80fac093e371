"""The labelling page in headless Chromium (Debian's /usr/bin/chromium) driven by Playwright: real clicks and
keys change the store; filters, undo, GP confidence after propagation; the JSON API's errors."""

from __future__ import annotations

import json
import shutil
import urllib.error
import urllib.request

import pytest
import torch
from fixtures.labeler import fake_labeler

from services.labeler.web import LabelerWeb

torch.set_num_threads(1)
CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

pytestmark = pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="Debian chromium not installed")


@pytest.fixture
def served(tmp_path):
    lab, truth = fake_labeler(tmp_path, sets=6, per_set=4, video_of=lambda s: "vid0" if s < 4 else "vid1")
    web = LabelerWeb(lab, "127.0.0.1", 0).start()
    yield lab, web, truth
    web.stop()
    lab.close()


@pytest.fixture
def page(served):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        pg = browser.new_page()
        pg.set_default_timeout(20_000)
        yield pg
        browser.close()


def _open(page, web) -> None:
    page.goto(web.url)
    page.wait_for_selector("body[data-ready='1']")


def test_click_and_keyboard_labelling_changes_the_store(served, page):
    lab, web, _ = served
    _open(page, web)
    cards = page.locator(".card")
    assert cards.count() == 24
    assert page.locator(".card img[alt='depth']").count() == 24  # RGB and depth thumbnails
    first = cards.nth(0).get_attribute("data-pid")
    cards.nth(0).click()
    page.locator("nav#classes button[data-label='cans']").click()
    page.wait_for_function("document.getElementById('status').textContent.startsWith('labelled 1 as cans')")
    rec = lab.store.get(first)
    assert rec.label == "cans" and rec.label_source == "manual"
    # after a label the selection moves on; the keyboard labels the next one ("3" = the third class)
    second = cards.nth(1).get_attribute("data-pid")
    page.wait_for_selector(f".card.selected[data-pid='{second}']")
    page.keyboard.press("3")
    page.wait_for_function("document.getElementById('status').textContent.includes('as chains')")
    assert lab.store.get(second).label == "chains"
    # several at once: ctrl-click adds to the selection
    cards.nth(4).click()
    cards.nth(5).click(modifiers=["Control"])
    page.keyboard.press("0")
    page.wait_for_function(
        "document.getElementById('status').textContent.startsWith('labelled 2 as wood_blocks')"
    )
    ids = [cards.nth(i).get_attribute("data-pid") for i in (4, 5)]
    assert [lab.store.get(i).label for i in ids] == ["wood_blocks", "wood_blocks"]
    # undo with the button, then with the key
    page.locator("#undo").click()
    page.wait_for_function("document.getElementById('status').textContent.startsWith('undid')")
    assert all(lab.store.get(i).label is None for i in ids)
    page.keyboard.press("u")
    page.wait_for_function("document.getElementById('status').textContent.includes('labels of 1')")
    assert lab.store.get(second).label is None and lab.store.get(first).label == "cans"


def test_filters(served, page):
    lab, web, _ = served
    some = [r.proposal_id for r in lab.store.query(limit=3)]
    lab.label(some, "gloves")
    _open(page, web)
    page.select_option("#filter", "unlabelled")
    page.wait_for_function("document.getElementById('grid').dataset.count === '21'")
    assert not set(some) & {page.locator(".card").nth(i).get_attribute("data-pid") for i in range(21)}
    page.select_option("#filter", "all")
    page.select_option("#label", "gloves")
    page.wait_for_function("document.getElementById('grid').dataset.count === '3'")
    page.select_option("#label", "")
    page.select_option("#video", "vid1")
    page.wait_for_function("document.getElementById('grid').dataset.count === '8'")
    pids = [page.locator(".card").nth(i).get_attribute("data-pid") for i in range(8)]
    assert all("/vid1/" in p for p in pids)


def test_propagate_shows_gp_confidence_and_suggest_order(served, page):
    lab, web, truth = served
    manual = []
    for pid in truth:
        if sum(truth[m] == truth[pid] for m in manual) < 2:
            manual.append(pid)
    for pid in manual:
        lab.label([pid], truth[pid])
    _open(page, web)
    page.fill("#tau", "0.7")
    page.locator("#propagate").click()
    page.wait_for_function(
        "document.getElementById('status').textContent.startsWith('GP assigned')", timeout=120_000
    )
    dec = lab.store.gp_decisions()
    assert len(dec) == 24 - len(manual)
    page.select_option("#filter", "gp")
    n_gp = sum(1 for d in dec.values() if d["label"] is not None)
    page.wait_for_function(f"document.getElementById('grid').dataset.count === '{n_gp}'")
    text = page.locator(".card").nth(0).inner_text()
    assert "GP:" in text and "(gp 0." in text
    # "suggest what to label next": the page's order is the GP's entropy order
    page.select_option("#filter", "unlabelled")
    page.select_option("#order", "suggest")
    page.wait_for_function("document.getElementById('grid').dataset.count !== undefined")
    page.wait_for_timeout(300)
    shown = [
        page.locator(".card").nth(i).get_attribute("data-pid") for i in range(page.locator(".card").count())
    ]
    ent = [dec[p]["entropy"] for p in shown]
    assert ent == sorted(ent, reverse=True)


def _get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _post(url: str, body: bytes, headers: dict[str, str] | None = None):
    req = urllib.request.Request(url, body, {"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_api_bad_input(served):
    lab, web, _ = served
    pid = lab.store.query(limit=1)[0].proposal_id
    h = web.session_headers()  # what the page's script sends: its session cookie and token
    code, body = _post(web.url + "api/label", json.dumps({"ids": ["no/such/1/0"], "label": "cans"}).encode(), h)
    assert code == 400 and "unknown proposal 'no/such/1/0'" in body["error"]
    code, body = _post(web.url + "api/label", json.dumps({"ids": [pid], "label": "banana"}).encode(), h)
    assert code == 400 and "unknown class 'banana'" in body["error"]
    code, body = _post(web.url + "api/label", b"{not json", h)
    assert code == 400 and "not valid JSON" in body["error"]
    code, body = _get(web.url + "api/items?filter=odd")
    assert code == 400 and "filter" in body["error"]
    code, body = _get(web.url + "api/thumb/99999/rgb.png")
    assert code == 400 and "no proposal with row id 99999" in body["error"]
    code, body = _get(web.url + "api/nothing")
    assert code == 404
    assert lab.store.get(pid).label is None
