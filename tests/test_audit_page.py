"""The audit page in real headless Chromium (selenium + Debian's chromium / chromium-driver):
sorting, filtering, the row and scene views, pictures, the stale banner, the 1400 px layout, size.

Skips cleanly when chromium, chromedriver or selenium are missing
(``apt-get install -y chromium chromium-driver``, ``pip install selenium``).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.audit.data import SCALAR_COLUMNS, load_rows
from labelgen.audit.report import run_audit
from labelgen.cli import cli

ACCEPTED_PICTURES = 2  # so that some accepted rows of the demo build have no pictures


def _chrome_paths() -> tuple[str, str]:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    drv = shutil.which("chromedriver")
    if exe is None or drv is None:
        pytest.skip("chromium / chromedriver are not installed (apt-get install -y chromium chromium-driver)")
    pytest.importorskip("selenium", reason="selenium is not installed (pip install selenium)")
    return exe, drv


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    exe, drv = _chrome_paths()
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = exe
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--window-size=1400,1000",
        f"--user-data-dir={tmp_path_factory.mktemp('chrome-profile')}",
    ):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(drv), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def build(injected_demo_build, tmp_path_factory) -> Path:
    out = copy_build(injected_demo_build, tmp_path_factory.mktemp("page") / "labels")
    run_audit(out, examples=1, progress=False, pictures_accepted=ACCEPTED_PICTURES)
    return out


@pytest.fixture(scope="module")
def rows(build) -> list[dict]:
    """Every row of the build as the audit reads it (verdicts joined), in the report's order."""
    table, _ = load_rows(build, [*SCALAR_COLUMNS, "width", "height"])
    out = []
    for r in table.to_pylist():
        r["verdict"] = "error" if r["error"] is not None else ("accepted" if r["accepted"] else "rejected")
        out.append(r)
    return out


def _open(driver, page: Path, fragment: str = "") -> None:
    driver.get(page.resolve().as_uri() + fragment)
    _wait(driver, "return document.getElementById('row-count').dataset.matching !== undefined")


def _wait(driver, script: str, timeout: float = 20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for: {script}")


def _until(check, what: str, timeout: float = 20.0) -> None:
    """Poll ``check()`` until it is true: a link changes ``location.hash`` and the page routes on the
    ``hashchange`` event, which the browser dispatches after ``click()`` has returned."""
    end = time.monotonic() + timeout
    while not check():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for: {what}")
        time.sleep(0.05)


def _column(driver, key: str, table: str = "rows-table") -> list[str]:
    """The text of column ``key`` in the visible body rows of ``table``."""
    return driver.execute_script(
        "const t = document.getElementById(arguments[0]);"
        "const k = [...t.querySelectorAll('thead th')].findIndex((th) => th.dataset.key === arguments[1]);"
        "return [...t.querySelectorAll('tbody tr')].map((tr) => tr.children[k].textContent);",
        table,
        key,
    )


def _visible_rows(driver) -> int:
    return driver.execute_script("return document.querySelectorAll('#rows-table tbody tr').length")


def _header(driver, key: str):
    from selenium.webdriver.common.by import By

    return driver.find_element(By.CSS_SELECTOR, f"#rows-table th[data-key='{key}']")


def test_every_row_is_in_the_table_with_its_verdict(browser, build, rows):
    _open(browser, build / "audit" / "index.html")
    assert _visible_rows(browser) == len(rows) == 18
    assert [int(i) for i in _column(browser, "#")] == list(range(len(rows)))
    assert _column(browser, "verdict") == [r["verdict"] for r in rows]
    assert _column(browser, "scene") == [r["scene"] for r in rows]
    assert _column(browser, "rules") == [", ".join(r["reasons"] or []) for r in rows]
    manifest = json.loads((build / "manifest.json").read_text())
    assert _column(browser, "verdict").count("rejected") == manifest["totals"]["rejected"] > 0


def test_clicking_a_header_sorts_the_rows_numerically_and_again_reverses(browser, build, rows):
    _open(browser, build / "audit" / "index.html")
    key = "overlap"  # values like 100, 99.98, 81.85: text order and numeric order differ
    values = [r[key] for r in rows]
    numeric = sorted(range(len(rows)), key=lambda i: (values[i] is None, values[i] if values[i] is not None else 0, i))
    text = sorted(range(len(rows)), key=lambda i: (str(values[i]), i))
    assert numeric != text, "the demo build should have overlaps whose text order differs"
    _header(browser, key).click()
    assert [int(i) for i in _column(browser, "#")] == numeric
    assert _header(browser, key).get_attribute("aria-sort") == "ascending"
    _header(browser, key).click()
    shown = [float(v) for v in _column(browser, key) if v != "-"]
    assert shown == sorted(shown, reverse=True) and len(shown) == sum(v is not None for v in values)
    assert _header(browser, key).get_attribute("aria-sort") == "descending"
    _header(browser, "camera").click()  # text columns sort as text
    assert _column(browser, "camera") == sorted(r["camera"] for r in rows)


def test_typing_a_filter_reduces_the_rows(browser, build, rows):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    _open(browser, build / "audit" / "index.html")
    box = browser.find_element(By.ID, "row-filter")
    box.send_keys("cam_front_left")  # a word: case-insensitive substring of the row's text
    want = sum(r["camera"] == "CAM_FRONT_LEFT" for r in rows)
    assert 0 < want < len(rows)
    assert _visible_rows(browser) == want
    assert set(_column(browser, "camera")) == {"CAM_FRONT_LEFT"}
    box.clear()
    box.send_keys("abs_rel>0.2")  # a comparison of a numeric column
    want = sum(r["abs_rel"] is not None and r["abs_rel"] > 0.2 for r in rows)
    assert 0 < want < len(rows)
    assert _visible_rows(browser) == want
    assert int(browser.find_element(By.ID, "row-count").get_attribute("data-matching")) == want
    box.clear()
    box.send_keys(" ")  # clear() fires no input event in every driver: type to refresh
    assert _visible_rows(browser) == len(rows)
    Select(browser.find_element(By.ID, "verdict-filter")).select_by_value("rejected")
    assert _visible_rows(browser) == sum(r["verdict"] == "rejected" for r in rows)
    pattern = next(p for r in rows if r["verdict"] == "rejected" for p in r["patterns"])
    Select(browser.find_element(By.ID, "pattern-filter")).select_by_value(pattern)
    assert _visible_rows(browser) == sum(r["verdict"] == "rejected" and pattern in r["patterns"] for r in rows)


def test_following_a_rows_link_shows_its_pictures(browser, build, rows):
    from selenium.webdriver.common.by import By

    _open(browser, build / "audit" / "index.html")
    i = next(k for k, r in enumerate(rows) if r["verdict"] == "rejected")
    browser.find_element(By.CSS_SELECTOR, f"#rows-table tr[data-index='{i}'] a.row-link").click()
    view = browser.find_element(By.ID, "row-view")
    _until(view.is_displayed, "the row view")
    assert browser.execute_script("return location.hash") == f"#row={i}"
    assert rows[i]["scene"] in view.text and rows[i]["camera"] in view.text
    kinds = _wait(
        browser,
        "const imgs = [...document.querySelectorAll('#row-view img')];"
        "return imgs.length && imgs.every((im) => im.complete && im.naturalWidth > 0) && imgs.map((im) => im.dataset.kind);",
    )
    assert sorted(kinds) == ["depth", "error", "image", "lidar"]
    for img in view.find_elements(By.TAG_NAME, "img"):
        assert img.is_displayed() and img.get_attribute("src").endswith(".webp")
    # the depth panel carries its colour bar (metres) below the picture: taller than the image's aspect
    w, h = browser.execute_script(
        "const im = document.querySelector(\"#row-view img[data-kind='depth']\"); return [im.naturalWidth, im.naturalHeight]"
    )
    assert h > w * rows[i]["height"] / rows[i]["width"] + 20
    # an accepted row beyond the sampled ones says it has no pictures and how to draw them
    summary = json.loads((build / "audit" / "summary.json").read_text())
    assert summary["pictures"]["accepted"] == ACCEPTED_PICTURES
    pictured = browser.execute_script(
        "return Object.keys(JSON.parse(document.getElementById('audit-data').textContent).pictures).map(Number)"
    )
    j = next(k for k, r in enumerate(rows) if r["verdict"] == "accepted" and k not in pictured)
    browser.get(browser.current_url.split("#")[0] + f"#row={j}")
    note = _wait(browser, "const n = document.querySelector('#row-view .no-pictures'); return n && n.textContent")
    assert "No pictures" in note and f"--scene {rows[j]['scene']}" in note and "labelgen inspect" in note
    assert browser.find_elements(By.CSS_SELECTOR, "#row-view img") == []
    browser.find_element(By.CSS_SELECTOR, "#row-view a.close").click()
    _until(lambda: not view.is_displayed(), "the row view to close")


def test_the_scene_view_lists_that_scenes_rows(browser, build, rows):
    from selenium.webdriver.common.by import By

    _open(browser, build / "audit" / "index.html")
    scene = rows[0]["scene"]
    browser.find_element(By.CSS_SELECTOR, "#rows-table tbody tr a.scene-link").click()
    view = browser.find_element(By.ID, "scene-view")
    _until(lambda: view.is_displayed() and scene in view.text, f"the scene view of {scene}")
    mine = [k for k, r in enumerate(rows) if r["scene"] == scene]
    assert [int(i) for i in _column(browser, "#", "scene-rows")] == mine
    counts = {e.get_attribute("data-count"): int(e.text) for e in view.find_elements(By.CSS_SELECTOR, "td[data-count]")}
    assert counts["images"] == len(mine)
    assert counts["rejected"] == sum(rows[k]["verdict"] == "rejected" for k in mine)
    # the per-scene table of the page links to the same view
    _open(browser, build / "audit" / "index.html")
    browser.find_element(By.CSS_SELECTOR, "#per-scene ~ div a.scene-link").click()
    _until(browser.find_element(By.ID, "scene-view").is_displayed, "the scene view")
    # and a row of the scene view opens that row
    browser.find_element(By.CSS_SELECTOR, "#scene-rows a.row-link").click()
    _until(browser.find_element(By.ID, "row-view").is_displayed, "the row view")
    assert not browser.find_element(By.ID, "scene-view").is_displayed()


def test_the_page_fits_a_1400_px_window(browser, build):
    _open(browser, build / "audit" / "index.html")
    assert browser.execute_script("return window.innerWidth") <= 1400
    assert browser.execute_script("return document.documentElement.scrollWidth <= window.innerWidth")
    # every table either fits the page or sits in a container that scrolls sideways
    cut = browser.execute_script(
        "return [...document.querySelectorAll('table')].filter((t) => {"
        "  const r = t.getBoundingClientRect(); if (r.right <= window.innerWidth) return false;"
        "  for (let e = t.parentElement; e; e = e.parentElement) {"
        "    const o = getComputedStyle(e).overflowX; if ((o === 'auto' || o === 'scroll') && e.getBoundingClientRect().right <= window.innerWidth) return false; }"
        "  return true; }).map((t) => t.id || t.outerHTML.slice(0, 80));"
    )
    assert cut == []
    # the wide table of every row scrolls inside its container
    assert browser.execute_script(
        "const w = document.getElementById('rows-wrap'); return w.scrollWidth > w.clientWidth"
    )


def test_the_stale_banner_appears_after_a_refilter_changes_the_verdicts(browser, build, tmp_path):
    from selenium.webdriver.common.by import By

    out = copy_build(build, tmp_path / "labels")
    assert CliRunner().invoke(cli, ["audit", str(out), "--quiet"]).exit_code == 0
    old = json.loads((out / "manifest.json").read_text())["totals"]
    page = out / "audit" / "index.html"
    _open(browser, page)
    banner = browser.find_element(By.ID, "stale-banner")
    assert banner.get_attribute("data-state") == "current" and not banner.is_displayed()
    cfg = tmp_path / "tight.toml"
    cfg.write_text("[filter.nuscenes]\nabs_rel_max = 0.01\ndelta1_min = 0.99\n")
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    _open(browser, page)  # the same, unchanged page file
    banner = browser.find_element(By.ID, "stale-banner")
    assert banner.is_displayed() and banner.get_attribute("data-state") == "stale"
    assert "stale" in banner.text and f"now {manifest['totals']['accepted']} accepted" in banner.text
    assert f"this report shows {old['accepted']} accepted, {old['rejected']} rejected" in banner.text
    assert "The thresholds changed (verdict hash" in banner.text
    assert f"labelgen audit {out}" in banner.text
    # a new audit is current again
    assert CliRunner().invoke(cli, ["audit", str(out), "--quiet"]).exit_code == 0
    _open(browser, page)
    assert not browser.find_element(By.ID, "stale-banner").is_displayed()
    # without the state file the page cannot tell, and says so
    (out / "audit" / "verdicts_state.js").unlink()
    _open(browser, page)
    banner = browser.find_element(By.ID, "stale-banner")
    assert banner.is_displayed() and banner.get_attribute("data-state") == "unknown"


def test_the_stale_banner_says_what_changed_when_the_counts_did_not(browser, build, tmp_path, monkeypatch):
    """A re-judge that changes only which rules fired: the banner names the rule counts and the new
    thresholds' hash instead of two equal totals; paths in the page are absolute, the title names
    the build's parent folder."""
    from selenium.webdriver.common.by import By

    out = copy_build(build, tmp_path / "d" / "labels")
    monkeypatch.chdir(tmp_path)
    assert CliRunner().invoke(cli, ["audit", "d/labels", "--quiet"]).exit_code == 0  # a relative path, as typed
    before = json.loads((out / "manifest.json").read_text())
    cfg = tmp_path / "loose.toml"
    cfg.write_text("[filter.nuscenes]\nabs_rel_max = 100.0\n")  # high_abs_rel off; low_delta1 rejects the same rows
    result = CliRunner().invoke(cli, ["build", "--out", "d/labels", "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    after = json.loads((out / "manifest.json").read_text())
    assert after["totals"] == before["totals"] and after["rules"] != before["rules"]  # the case this test is about
    page = out / "audit" / "index.html"
    _open(browser, page)
    banner = browser.find_element(By.ID, "stale-banner")
    assert banner.is_displayed() and banner.get_attribute("data-state") == "stale"
    text = banner.text
    t = after["totals"]
    assert f"the same counts ({t['accepted']} accepted, {t['rejected']} rejected, {t['errors']} errors)" in text
    assert "this report shows" not in text
    n = before["rules"]["high_abs_rel"]
    assert f"the rules that fired changed (high_abs_rel: {n} \u2192 0)" in text, text
    assert f"verdict hash {before['verdict_sha256'][:12]} \u2192 {after['verdict_sha256'][:12]}" in text
    absolute = str(out.resolve())
    assert text.endswith(f"Re-run: labelgen audit {absolute}")
    assert f"Build {absolute} " in browser.find_element(By.TAG_NAME, "main").text
    assert browser.title == "labelgen audit: d/labels"
    # a state file of an older labelgen (fingerprint and totals only): the same counts, nothing more to tell
    state = {"verdicts_fingerprint": "0" * 64, "totals": after["totals"]}
    (out / "audit" / "verdicts_state.js").write_text(f"window.labelgenVerdicts = {json.dumps(state)};\n")
    _open(browser, page)
    text = browser.find_element(By.ID, "stale-banner").text
    assert "the same counts" in text and "but the verdict files were rewritten" in text, text
    assert "rules that fired" not in text and "thresholds changed" not in text
