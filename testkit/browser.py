"""Headless Chromium through Playwright, for the page's tests and benchmarks: the browser, and a page
that fails its user if the page threw."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def chromium(executable: str | None) -> Iterator[Any]:
    """The Chromium at executable (None: Playwright's own), headless, with --no-sandbox as the page's tests
    have always run it."""
    from playwright.sync_api import sync_playwright  # an optional dependency: imported when a page is wanted

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        try:
            yield browser
        finally:
            browser.close()


@contextmanager
def checked_page(browser: Any, width: int = 1280, height: int = 800) -> Iterator[Any]:
    """A page in a context of its own at width × height px; on the way out, that no script error escaped."""
    ctx = browser.new_context(viewport={"width": width, "height": height})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        yield page
    finally:
        ctx.close()
    assert errors == [], errors
