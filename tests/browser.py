"""A headless Chromium for the viewer: Debian's ``chromium`` and ``chromium-driver`` through
selenium (from the dev extra). The test set-up installs the two packages when they are missing
(as root, with apt-get); nothing is downloaded by selenium itself (both paths are given, so
Selenium Manager never runs) and the browser talks to the loopback server only.

Also the README's screenshot, from a checkpoint::

    python -m tests.browser --checkpoint CHECKPOINT_DIR --out docs/viewer.png
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time

PACKAGES = ("chromium", "chromium-driver")
WINDOW = (1520, 900)


class BrowserUnavailable(RuntimeError):
    pass


def chromium_paths() -> tuple[str, str] | None:
    chrome = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (chrome, driver) if chrome and driver else None


def ensure_chromium() -> tuple[str, str]:
    """(chromium, chromedriver); installs Debian's packages first when they are missing
    (``apt-get update`` once, then ``apt-get install -y chromium chromium-driver``).
    :class:`BrowserUnavailable` where that is impossible (not root, no apt-get)."""
    found = chromium_paths()
    if found:
        return found
    if not shutil.which("apt-get"):
        raise BrowserUnavailable("chromium/chromedriver are missing and there is no apt-get "
                                 "to install them")
    if os.geteuid() != 0:
        raise BrowserUnavailable("chromium/chromedriver are missing; install them as root: "
                                 "apt-get install -y " + " ".join(PACKAGES))
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
    subprocess.run(["apt-get", "install", "-y", "-qq", *PACKAGES], check=True, env=env)
    found = chromium_paths()
    if not found:
        raise BrowserUnavailable("apt-get installed " + " ".join(PACKAGES) +
                                 " but chromium/chromedriver are not on PATH")
    return found


def headless_chrome(window=WINDOW):
    """A selenium Chrome driver on Debian's chromium, headless, console logs kept."""
    os.environ.setdefault("SE_AVOID_STATS", "true")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chrome, driver = ensure_chromium()
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                f"--window-size={window[0]},{window[1]}", "--hide-scrollbars",
                "--force-device-scale-factor=1", "--no-first-run", "--disable-sync",
                "--disable-extensions", "--disable-component-update",
                "--disable-background-networking", "--disable-default-apps",
                "--disable-features=Translate,MediaRouter,OptimizationHints",
                "--metrics-recording-only", "--no-default-browser-check"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(executable_path=driver), options=opts)
    # the window size includes the browser's frame: make the page's viewport `window`
    inner = d.execute_script("return [window.innerWidth, window.innerHeight]")
    d.set_window_size(2 * window[0] - inner[0], 2 * window[1] - inner[1])
    return d


def console_errors(driver) -> list[dict]:
    """The browser console's errors (level SEVERE) since the last call."""
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def wait_for(predicate, timeout_s: float = 60.0, what: str = "condition", poll_s: float = 0.05):
    t0 = time.monotonic()
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{what}: not within {timeout_s:g} s")
        time.sleep(poll_s)


def open_viewer(driver, base_url: str, timeout_s: float = 60.0) -> None:
    from selenium.webdriver.common.by import By

    driver.get(base_url + "/viewer")
    wait_for(lambda: driver.find_element(By.ID, "model-info").text.startswith("model "),
             timeout_s, "the page loading /v1/model")


def set_field(driver, element_id: str, value) -> None:
    """Type ``value`` into an input (a change event follows, as when a person types it)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    el = driver.find_element(By.ID, element_id)
    el.clear()
    el.send_keys(str(value) + Keys.TAB)


def select(driver, element_id: str, value: str) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    Select(driver.find_element(By.ID, element_id)).select_by_value(value)


def updates(driver) -> int:
    from selenium.webdriver.common.by import By

    return int(driver.find_element(By.ID, "frame-counter").get_attribute("data-updates") or 0)


def play(driver, frames: int, timeout_s: float = 120.0) -> None:
    """Play ``frames`` frames of the current source from its start and wait for the end."""
    from selenium.webdriver.common.by import By

    set_field(driver, "count", frames)
    before = updates(driver)
    driver.find_element(By.ID, "play").click()
    wait_for(lambda: updates(driver) >= before + frames
             and driver.find_element(By.ID, "status").text == "ended", timeout_s,
             f"{frames} frames played")


def main(argv=None) -> int:
    """Write the README's screenshot: a loopback server on a checkpoint, N frames played."""
    import argparse

    from serving.app import create_app
    from serving.config import ServingConfig
    from serving.loopback import loopback_server

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", default="docs/viewer.png")
    p.add_argument("--split", default="val")
    p.add_argument("--scene", type=int, default=0)
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--top-k", default="2")
    p.add_argument("--window", default="1520x680", help="browser window WxH")
    args = p.parse_args(argv)
    window = tuple(int(v) for v in args.window.split("x"))
    cfg = ServingConfig(model=args.checkpoint, backend="torch", threads=1, warmup=False)
    app = create_app(cfg)
    with loopback_server(app) as url:
        assert app.state.service.wait_ready(120), app.state.service.error
        driver = headless_chrome(window)
        try:
            open_viewer(driver, url)
            select(driver, "split", args.split)
            set_field(driver, "scene", args.scene)
            set_field(driver, "start", args.start)
            select(driver, "top-k", args.top_k)
            play(driver, args.frames, timeout_s=600)
            time.sleep(0.3)
            driver.save_screenshot(args.out)
            errors = console_errors(driver)
        finally:
            driver.quit()
    print(f"wrote {args.out}; console errors: {errors or 'none'}")
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
