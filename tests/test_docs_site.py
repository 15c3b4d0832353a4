"""The documentation site builds with no warning and renders in a real browser.

The site is built with Sphinx (warnings as errors) into a temporary folder; headless Chromium
(Debian's ``chromium`` and ``chromium-driver``, driven by selenium) opens its index and its results
page from ``file://`` and the test asserts that each page rendered: text in the body, every image
loaded (``complete`` and a natural width), no SEVERE message on the browser's console. A
screenshot of each page is saved beside the build (its path is printed); with
``ETC_GYM_DOCS_SCREENSHOTS=<folder>`` (``tools/check_docs.sh`` sets ``docs/_build/screenshots``) a
copy is kept there too.

Without Sphinx, selenium, chromium or chromedriver the test skips with the reason, except where
the environment variable ``CI`` is set (CI sets ``CI=true``): there a missing tool fails it.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def _missing(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI is set: .ci/run installs it)")
    pytest.skip(reason)


def _tools() -> tuple[str, str]:
    for module in ("sphinx", "furo", "myst_parser", "selenium"):
        if importlib.util.find_spec(module) is None:
            _missing(f"{module} is not installed (pip install -e '.[docs]')")
    browser = next((path for path in map(shutil.which, BROWSERS) if path), None)
    if browser is None:
        _missing("no chromium on PATH (apt-get install chromium chromium-driver)")
    driver = shutil.which("chromedriver")
    if driver is None:
        _missing("no chromedriver on PATH (apt-get install chromium-driver)")
    return browser, driver  # type: ignore[return-value]


@pytest.fixture(scope="session")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site built with ``-W`` (warnings are errors) into a temporary folder."""
    _tools()
    out = tmp_path_factory.mktemp("docs")
    html = out / "html"
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html"]
    command += ["-d", str(out / "doctrees"), str(DOCS), str(html)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    build = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert build.returncode == 0, f"the docs build failed or warned:\n{build.stdout}\n{build.stderr}"
    assert not build.stderr.strip(), f"the docs build printed warnings:\n{build.stderr}"
    return html


@pytest.fixture(scope="session")
def browser():
    chromium, chromedriver = _tools()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        options.add_argument(argument)
    options.add_argument("--window-size=1280,1800")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=chromedriver), options=options)
    driver.set_page_load_timeout(120)
    try:
        yield driver
    finally:
        driver.quit()


def _open(driver, page: Path) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    driver.get_log("browser")  # drop what earlier pages logged
    driver.get(page.as_uri())
    WebDriverWait(driver, 60).until(lambda d: d.execute_script("return document.readyState") == "complete")
    # images below the fold may load lazily: wait until every one has finished
    WebDriverWait(driver, 60).until(
        lambda d: d.execute_script("return Array.from(document.images).every(i => i.complete)")
    )


def _screenshot(driver, site: Path, name: str) -> Path:
    path = site.parent / "screenshots" / f"{name}.png"
    path.parent.mkdir(exist_ok=True)
    assert driver.save_screenshot(str(path)), "the screenshot was not written"
    print(f"screenshot: {path}")
    keep = os.environ.get("ETC_GYM_DOCS_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        kept = Path(keep) / f"{name}.png"
        shutil.copyfile(path, kept)
        print(f"screenshot kept: {kept}")
    return path


PAGES = [
    ("index.html", 3, "etc-gym"),
    ("results.html", 5, "Learned against analytic triggers behind the certificate"),
    ("plants/mip.html", 1, "The Mobile Inverted Pendulum robot"),
]
"""Pages opened, the content images each must show at least, a heading each must show."""
SECTIONS = {"results.html": "learned-against-analytic-triggers-behind-the-certificate"}
"""A section of a page also photographed, scrolled into view."""


def _check_page(driver, site: Path, page: str, min_images: int, heading: str) -> None:
    from selenium.webdriver.common.by import By

    _open(driver, site / page)
    body = driver.find_element(By.TAG_NAME, "body").text
    assert len(body) > 500, f"{page} rendered almost no text: {body[:200]!r}"
    assert heading in body, f"{page} does not show {heading!r}"
    images = driver.execute_script(
        "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])"
    )
    content_images = [img for img in images if not str(img[0]).startswith("data:")]
    assert len(content_images) >= min_images, f"{page} shows {len(content_images)} images: {images}"
    broken = [src for src, complete, width in images if not (complete and width > 0)]
    assert not broken, f"{page}: images that did not load: {broken}"
    severe = [entry for entry in driver.get_log("browser") if entry.get("level") == "SEVERE"]
    assert not severe, f"{page}: console errors: {severe}"
    height = driver.execute_script("return document.body.scrollHeight")
    assert height > 800, f"{page} is {height} px high: not laid out"
    shot = _screenshot(driver, site, page.replace("/", "_").removesuffix(".html"))
    assert shot.stat().st_size > 20_000, f"the screenshot of {page} is nearly blank"
    section = SECTIONS.get(page)
    if section:
        found = driver.execute_script(
            "const s = document.getElementById(arguments[0]); if (!s) { return null; }"
            " window.scrollTo({top: s.getBoundingClientRect().top + window.scrollY, behavior: 'instant'});"
            " return window.scrollY;",
            section,
        )
        assert found, f"{page} has no section #{section} (or it did not scroll there: {found})"
        _screenshot(driver, site, f"{page.removesuffix('.html')}_{section[:40]}")


def test_site_renders_in_chromium(site: Path, browser) -> None:
    """One test for every page, so that a parallel run builds the site and starts the browser once."""
    for page, min_images, heading in PAGES:
        _check_page(browser, site, page, min_images, heading)


def test_every_source_link_back_to_the_docs_lands_on_an_anchor(site: Path) -> None:
    """The "[docs]" links of the highlighted source pages (sphinx.ext.viewcode) name an anchor that
    exists on the page they point to (an object documented under two packages once broke one)."""
    import re
    from urllib.parse import urlsplit

    anchors: dict[Path, set[str]] = {}
    broken, links = [], 0
    for source in sorted((site / "_modules").rglob("*.html")):
        for href in re.findall(r'class="viewcode-back" href="([^"]+)"', source.read_text(encoding="utf-8")):
            links += 1
            parts = urlsplit(href)
            page = (source.parent / parts.path).resolve()
            if page not in anchors:
                text = page.read_text(encoding="utf-8") if page.is_file() else ""
                anchors[page] = set(re.findall(r'id="([^"]+)"', text))
            if parts.fragment not in anchors[page]:
                broken.append(f"{source.relative_to(site)} -> {href}")
    assert links > 50, f"only {links} source links found"
    assert not broken, broken


def test_tables_fit_and_frames_are_links_at_1280_px(site: Path, browser) -> None:
    """At the browser's 1280 px no table of the environments page is wider than its column, and the
    index's frames are shown at the content's width and link to the plant pages."""
    _open(browser, site / "environments.html")
    overflowing = browser.execute_script(
        "return Array.from(document.querySelectorAll('article table')).filter("
        "t => t.scrollWidth > t.parentElement.clientWidth + 1).map(t => t.innerText.slice(0, 80))"
    )
    assert not overflowing, f"tables wider than the page at 1280 px: {overflowing}"
    _open(browser, site / "index.html")
    frames = browser.execute_script(
        "return Array.from(document.querySelectorAll('article img')).filter(i => i.src.includes('render_'))"
        ".map(i => [i.closest('a') ? i.closest('a').getAttribute('href') : null, i.getBoundingClientRect().width])"
    )
    assert len(frames) == 3, frames
    for href, width in frames:
        assert href is not None and href.startswith("plants/"), frames
        assert width >= 600, f"a frame shown {width:.0f} px wide is not readable: {frames}"
