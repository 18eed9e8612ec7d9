"""The viewer in a real headless browser: Debian's chromium and its driver through selenium,
against a loopback ``prismad serve`` app with the extra-small model (random weights, as in the
other serving tests). The session fixture installs chromium when it is missing."""

from __future__ import annotations

import os
import shutil

import cv2
import pytest

from prismad.checkpoint import save_checkpoint
from prismad.config import CAMERA_NAMES, EXPERT_NAMES
from serving.app import create_app
from serving.config import ServingConfig
from tests.browser import (BrowserUnavailable, console_errors, headless_chrome, open_viewer, play,
                           select, updates, wait_for)
from tests.serving_helpers import live_server

pytest.importorskip("selenium", reason="selenium is in the dev extra")
from selenium.webdriver.common.by import By  # noqa: E402


@pytest.fixture(scope="session")
def browser():
    try:
        driver = headless_chrome()
    except BrowserUnavailable as exc:
        pytest.skip(str(exc))
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture(scope="module")
def server(xs_model, tmp_path_factory):
    ckpt = save_checkpoint(xs_model, tmp_path_factory.mktemp("xs_ckpt_browser"))
    cfg = ServingConfig(model=str(ckpt), backend="torch", threads=1, max_batch_size=2,
                        max_queue_delay_ms=1, warmup=False)
    app = create_app(cfg)
    with live_server(app) as url:
        assert app.state.service.wait_ready(60)
        yield url


def bar(driver, head: str, expert: str):
    return driver.find_element(By.CSS_SELECTOR, f'.bar[data-head="{head}"][data-expert="{expert}"]')


def test_viewer_plays_frames_through_the_api(browser, server, tmp_path):
    d = browser
    open_viewer(d, server)
    assert "127.0.0.1" in d.current_url
    select(d, "top-k", "3")
    # count the frame counter's updates in the page itself
    d.execute_script("""
        window.__counterChanges = 0;
        new MutationObserver(() => { window.__counterChanges += 1; })
          .observe(document.getElementById('frame-counter'),
                   {childList: true, characterData: true, subtree: true});""")
    play(d, 5)
    assert d.execute_script("return window.__counterChanges") == 5
    assert updates(d) == 5
    assert d.find_element(By.ID, "frame-counter").text.startswith("frame 5 / 5")

    # six camera images, in the camera order of docs/ARCHITECTURE.md §2, decoded, all of the last frame
    imgs = d.find_elements(By.CSS_SELECTOR, "#cameras img")
    assert [i.get_attribute("id") for i in imgs] == [f"cam-{c}" for c in CAMERA_NAMES]
    for img in imgs:
        assert d.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img) == 480
        assert img.get_attribute("data-frame") == "4"
    # the BEV: drawn for that frame, the plan's six waypoints, the ground truth, not blank
    bev = d.find_element(By.ID, "bev")
    assert bev.get_attribute("data-frame") == "4"
    assert bev.get_attribute("data-plan-points") == "6"
    assert int(bev.get_attribute("data-gt-boxes")) > 0
    colours = d.execute_script("""
        const c = document.getElementById('bev'), x = c.getContext('2d');
        const px = x.getImageData(0, 0, c.width, c.height).data, seen = new Set();
        for (let i = 0; i < px.length; i += 4 * 7) seen.add((px[i] << 16) | (px[i+1] << 8) | px[i+2]);
        return seen.size;""")
    assert colours > 20
    # expert bars: a weight per expert and head, summing to one (this random router is sharp,
    # so some show 0.0000); top-3 executes all three
    for head in ("motion", "planning"):
        weights = [float(bar(d, head, e).get_attribute("data-weight")) for e in EXPERT_NAMES]
        assert abs(sum(weights) - 1) < 1e-3 and all(w >= 0 for w in weights)
    assert d.find_element(By.ID, "executed").text == ", ".join(EXPERT_NAMES)
    for tid in ("t-decode", "t-queue", "t-inference", "t-total", "t-rtt", "fps"):
        assert float(d.find_element(By.ID, tid).text) >= 0, tid

    shot = tmp_path / "viewer.png"
    assert d.save_screenshot(str(shot))
    pic = cv2.imread(str(shot))
    assert pic is not None and pic.shape[1] >= 1200 and pic.std() > 10
    if os.environ.get("PRISMAD_VIEWER_SCREENSHOT"):  # keep a copy where asked
        shutil.copy(shot, os.environ["PRISMAD_VIEWER_SCREENSHOT"])

    # top-K 1, sent with the next frame: geometry and intent get nothing, in both heads
    select(d, "top-k", "1")
    d.find_element(By.ID, "step").click()  # the scene ended: the step starts it again
    wait_for(lambda: updates(d) == 6, 60, "one more frame")
    for head in ("motion", "planning"):
        assert bar(d, head, "interaction").get_attribute("data-weight") == "1.0000"
        for e in ("geometry", "intent"):
            b = bar(d, head, e)
            assert b.get_attribute("data-weight") == "0.0000", (head, e)
            fill = b.find_element(By.CSS_SELECTOR, ".fill")
            assert fill.get_attribute("style") == "width: 0%;", (head, e)  # the bar's length
            assert "executed" not in b.get_attribute("class")
    assert d.find_element(By.ID, "executed").text == "interaction"
    assert d.find_element(By.ID, "frame-counter").text.startswith("frame 1 / 5")

    # the expert mask and the command override go with the request too
    select(d, "top-k", "3")
    d.find_element(By.ID, "expert-intent").click()  # uncheck intent
    select(d, "command", "left")
    d.find_element(By.ID, "step").click()
    wait_for(lambda: updates(d) == 7, 60, "a frame with the mask")
    for head in ("motion", "planning"):
        assert bar(d, head, "intent").get_attribute("data-weight") == "0.0000"
    assert d.find_element(By.ID, "executed").text == "interaction, geometry"
    assert "command left" in d.find_element(By.ID, "frame-info").text

    assert d.find_element(By.ID, "status").get_attribute("data-state") != "error"
    assert console_errors(d) == []


def test_viewer_plays_the_users_own_frames(browser, server, tmp_path):
    """The file picker: two frames of six images named by camera, one meta JSON each."""
    import json

    from tests.serving_helpers import camera_images

    paths = []
    for k in range(2):
        for name, img in zip(CAMERA_NAMES, camera_images(k, 90, 160)):
            p = tmp_path / f"{k:04d}_{name}.png"
            cv2.imwrite(str(p), img[..., ::-1])
            paths.append(p)
        meta = {"command": "left", "timestamp_us": 1_000_000 + 500_000 * k,
                "ground_truth": {"ego_future": [[2.0 * i, 0.0] for i in range(1, 7)],
                                 "boxes": [], "map": []}}
        (tmp_path / f"{k:04d}.json").write_text(json.dumps(meta))
        paths.append(tmp_path / f"{k:04d}.json")
    d = browser
    open_viewer(d, server)
    select(d, "source", "files")
    d.find_element(By.ID, "files").send_keys("\n".join(str(p) for p in paths))
    wait_for(lambda: "2 frame(s) from files" in d.find_element(By.ID, "status").text, 10,
             "the files grouped into frames")
    before = updates(d)
    d.find_element(By.ID, "play").click()
    try:
        wait_for(lambda: updates(d) == before + 2
                 and d.find_element(By.ID, "status").text == "ended", 60, "two frames played")
    except TimeoutError as exc:
        raise AssertionError(d.find_element(By.ID, "status").text) from exc
    assert d.find_element(By.ID, "frame-counter").text.startswith("frame 2 / 2")
    for name in CAMERA_NAMES:
        img = d.find_element(By.ID, f"cam-{name}")
        assert img.get_attribute("src").startswith("blob:")
        assert d.execute_script("return arguments[0].naturalWidth", img) == 160
    assert "command left" in d.find_element(By.ID, "frame-info").text
    assert d.find_element(By.ID, "bev").get_attribute("data-plan-points") == "6"
    assert console_errors(d) == []
