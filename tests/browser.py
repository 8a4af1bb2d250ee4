"""Where the browser tests' Chromium is, and getting one when there is none.

``find_chromium`` looks, in this order, at ``$UDWER_CHROMIUM`` (a path the user chose: when it names no
executable that is an error, never a fall-through to another browser), ``chromium`` on ``PATH``
(Debian's ``/usr/bin/chromium``) and the Chromium of Playwright's own ``playwright install chromium``.

Run as a script (``make test`` does, before pytest) it provides one when none is found: Debian's
``chromium`` through apt when running as root with apt present, otherwise Playwright's download. It
never fails ``make test`` itself: without a browser the browser tests fail, each with the one line of
:data:`INSTALL_HINT`.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

ENV_VAR = "UDWER_CHROMIUM"
INSTALL_HINT = (f"no Chromium for the browser tests: install Debian's (`apt-get install chromium`, as root) or "
                f"Playwright's (`.venv/bin/python -m playwright install chromium`), or set {ENV_VAR} to a Chromium executable")
STEP_TIMEOUT_S = 600

log = logging.getLogger("browser")


class BrowserMissing(Exception):
    """No Chromium to launch; the message is one line that says what to install."""


def playwright_chromium() -> Path:
    """Where ``playwright install chromium`` puts its Chromium (it need not be there)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        return Path(p.chromium.executable_path)


def _executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def find_chromium(playwright_path: Path | None = None) -> Path:
    """The Chromium to launch; ``playwright_path`` is Playwright's own (asked of Playwright when None).

    Raises :class:`BrowserMissing` when there is none."""
    chosen = os.environ.get(ENV_VAR)
    if chosen:
        if not _executable(Path(chosen)):
            raise BrowserMissing(f"{ENV_VAR}={chosen} is not an executable: point it at a Chromium, or unset it to use "
                                 "the one on PATH or Playwright's")
        return Path(chosen)
    on_path = shutil.which("chromium")
    if on_path:
        return Path(on_path)
    own = playwright_path or playwright_chromium()
    if _executable(own):
        return own
    raise BrowserMissing(INSTALL_HINT)


def _step(what: str, command: list[str]) -> bool:
    log.info("%s: %s", what, " ".join(command))
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=STEP_TIMEOUT_S,
                              env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("%s failed: %s", what, exc)
        return False
    if done.returncode != 0:
        lines = [line.strip() for line in (done.stderr or done.stdout).splitlines() if line.strip()] or ["(no output)"]
        reason = next((line for line in lines if line.startswith(("E:", "Error"))), lines[-1])
        log.warning("%s failed (exit %d): %s", what, done.returncode, reason)
    return done.returncode == 0


def _found() -> Path | None:
    try:
        return find_chromium()
    except BrowserMissing as missing:
        log.info("%s", missing)
        return None


def provide() -> Path | None:
    """Find Chromium, or install it (apt as root, else Playwright's download); None when that fails too."""
    path = _found()
    if path is not None or os.environ.get(ENV_VAR):
        return path
    apt = shutil.which("apt-get")
    if apt and os.geteuid() == 0:
        if _step("apt-get update", [apt, "update"]) and _step("installing Debian's chromium", [apt, "install", "-y", "chromium"]):
            path = _found()
    else:
        log.info("apt-get %s: not installing Debian's chromium", "needs root" if apt else "is not on PATH")
    if path is None and _step("installing Playwright's chromium", [sys.executable, "-m", "playwright", "install", "chromium"]):
        path = _found()
    return path


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="browser tests: %(message)s")
    path = provide()
    if path is None:
        log.warning("none found or installed: the browser tests will fail")
    else:
        log.info("Chromium: %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
