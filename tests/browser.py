"""Headless Chromium for the view's browser tests (Debian's ``/usr/bin/chromium`` through Playwright).

``launch_chromium(playwright)`` starts the browser with the flags the tests rely on. The ``page``
fixture gives a fresh 1400x900 page of one browser shared by the session (started on first use,
closed when pytest ends); its console errors and uncaught exceptions are collected in the
``page_errors`` fixture (a list of strings, also ``console_errors(page)``). Import the fixtures
into a test module::

    from tests import browser

    page = browser.page  # the fixtures, bound in the module (an import would be F811 for ruff)
    page_errors = browser.page_errors

A missing ``/usr/bin/chromium`` FAILS the test (CI installs it); it is never skipped.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
VIEWPORT = {"width": 1400, "height": 900}


def require_chromium() -> None:
    """Fail (not skip) when the browser or Playwright is missing: CI installs both."""
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: the view's browser tests need Debian's chromium "
                    "(apt-get install chromium)", pytrace=False)
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.fail("the Python package playwright is missing (pip install playwright)", pytrace=False)


def launch_chromium(playwright: Any) -> Any:
    """A headless Chromium ``BrowserContext`` with a fresh temporary ``--user-data-dir``.

    Playwright refuses ``--user-data-dir`` among the launch arguments, so the profile is given the
    way it accepts one: ``launch_persistent_context`` on a new temporary directory, removed when
    the context closes. The context has the page size the screenshots assume (1400x900).
    """
    require_chromium()
    profile = tempfile.mkdtemp(prefix="gcs-chromium-")
    try:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport=VIEWPORT, service_workers="block")
    except BaseException:
        shutil.rmtree(profile, ignore_errors=True)
        raise
    close = context.close

    def close_and_remove(*args: Any, **kwargs: Any) -> None:
        try:
            close(*args, **kwargs)
        finally:
            shutil.rmtree(profile, ignore_errors=True)

    context.close = close_and_remove
    atexit.register(shutil.rmtree, profile, ignore_errors=True)  # a context never closed
    return context


_CONTEXT = pytest.StashKey[Any]()
_ERRORS: weakref.WeakKeyDictionary[Any, list[str]] = weakref.WeakKeyDictionary()


def shared_context(config: pytest.Config) -> Any:
    """One browser for the whole session, started on first use and closed when pytest ends."""
    ctx = config.stash.get(_CONTEXT, None)
    if ctx is None:
        require_chromium()
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        try:
            ctx = launch_chromium(pw)
        except BaseException:
            pw.stop()
            raise

        def close() -> None:
            try:
                ctx.close()
            finally:
                pw.stop()

        config.add_cleanup(close)
        config.stash[_CONTEXT] = ctx
    return ctx


def console_errors(pg: Any) -> list[str]:
    """The console errors and uncaught exceptions seen so far on a page of the ``page`` fixture."""
    return _ERRORS.setdefault(pg, [])


@pytest.fixture
def page(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A fresh 1400x900 page of the session's browser; its errors in ``console_errors(page)``."""
    pg = shared_context(request.config).new_page()
    errors = console_errors(pg)
    pg.set_default_timeout(10_000)
    pg.on("console", lambda m: errors.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
    try:
        yield pg
    finally:
        pg.unroute_all(behavior="ignoreErrors")
        pg.close()


@pytest.fixture
def page_errors(page: Any) -> list[str]:
    """The ``page`` fixture's console errors and uncaught exceptions (the same list, filled as they come)."""
    return console_errors(page)
