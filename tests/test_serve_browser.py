"""The map page in a real browser: headless Chromium (Debian's, through Selenium and chromium-driver) loads the
page of a running ``citygeo serve``, uploads a label map and sees the answer drawn (a point and a view cone)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest
from helpers.serving import serving_files

ROOT = Path(__file__).resolve().parents[1]


def browser() -> tuple[str, str]:
    """(chromium, chromedriver), installed by scripts/browser.sh where missing; a skip with its reason where it
    cannot be."""
    def found() -> tuple[str | None, str | None]:
        return shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")

    chrome, driver = found()
    if chrome is None or driver is None:
        subprocess.run(["bash", str(ROOT / "scripts" / "browser.sh")], check=False, timeout=900)
        chrome, driver = found()
    if chrome is None or driver is None:
        pytest.skip("no chromium and chromium-driver, and they could not be installed (root apt-get): "
                    "apt-get install chromium chromium-driver")
    return chrome, driver


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    import uvicorn

    from pipeline.serve.app import create_app
    from pipeline.serve.workers import Pool

    files = serving_files(tmp_path_factory)
    port = free_port()
    app = create_app(Pool(files.run, workers=0, search="fast"))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    for _ in range(600):  # the map loads in the server's start-up
        if srv.started:
            break
        time.sleep(0.1)
    assert srv.started, "the service did not start"
    yield f"http://127.0.0.1:{port}", files
    srv.should_exit = True
    t.join(timeout=10)


def test_page_uploads_a_label_map_and_draws_the_answer(server):
    chrome, driver_path = browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    url, files = server
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    profile = tempfile.mkdtemp(prefix="citygeo-chromium-")
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
              f"--user-data-dir={profile}", "--window-size=1200,900"):
        opts.add_argument(a)
    drv = webdriver.Chrome(service=Service(driver_path), options=opts)
    try:
        drv.get(url + "/")
        wait = WebDriverWait(drv, 120)
        wait.until(lambda d: d.execute_script("return document.body.dataset.ready === 'true'"))
        n = len(drv.find_elements(By.CSS_SELECTOR, "#footprints path"))
        assert n > 0  # the footprints, as vectors
        drv.find_element(By.ID, "labels").send_keys(str(files.labels[0]))
        drv.find_element(By.ID, "go").click()
        wait.until(ec.presence_of_element_located((By.ID, "answer-point")))
        assert drv.find_element(By.ID, "cone").get_attribute("d").startswith("M")
        assert drv.execute_script("return window.citygeo.drawn") is True
        status = drv.find_element(By.ID, "status").text
        assert "confidence" in status, status
        assert drv.find_element(By.ID, "render-img").get_attribute("src").startswith("data:image/png;base64,")
        answer = drv.execute_script("return window.citygeo.answer")
        assert answer["crs"] == "EPSG:25833" and 52.4 < answer["lat"] < 52.6
        png = Path(profile) / "page.png"
        drv.save_screenshot(str(png))
        assert png.stat().st_size > 0
    finally:
        drv.quit()
        shutil.rmtree(profile, ignore_errors=True)
