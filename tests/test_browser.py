"""The browser tests find their Chromium, and without one fail with one line that says what to install."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from browser import ENV_VAR, INSTALL_HINT
from operator_rig import chromium

pytestmark = pytest.mark.system

TESTS = Path(__file__).resolve().parent
OPENS_A_PAGE = f"{TESTS / 'test_browser.py'}::test_the_rig_opens_a_page_in_the_chromium_it_finds"


def test_the_rig_opens_a_page_in_the_chromium_it_finds(tmp_path):
    with chromium(tmp_path / "profile") as browser:
        page = browser.new_page()
        page.set_content("<title>udwer</title><p id='x'>ok</p>")
        assert page.title() == "udwer" and page.locator("#x").inner_text() == "ok"


def closed_port_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"


def nowhere_env(tmp_path: Path) -> dict[str, str]:
    """No chromium on PATH, no apt-get, an empty Playwright browser folder, Playwright's download refused."""
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    env.update(PATH=str(Path(sys.executable).parent), PLAYWRIGHT_BROWSERS_PATH=str(tmp_path / "ms-playwright"),
               PLAYWRIGHT_DOWNLOAD_HOST=closed_port_url())
    return env


def run_opens_a_page(env: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", OPENS_A_PAGE, "-p", "no:cacheprovider", "--basetemp",
                           str(tmp_path / "inner")], env=env, cwd=TESTS.parent, capture_output=True, text=True,
                          timeout=300)


def assert_one_line_failure(result: subprocess.CompletedProcess, line: str) -> None:
    out = result.stdout + result.stderr
    assert result.returncode == 1, out
    assert "1 failed" in out and "Traceback" not in out and not re.search(r"\.py:\d", out), out
    failures = out.split(" FAILURES ")[1].split(" short test summary info ")[0]
    body = [text for text in failures.splitlines() if text.strip() and not text.startswith(("=", "_"))]
    assert body == [line], out


def test_a_chosen_chromium_that_is_not_there_fails_a_browser_test_with_one_line(tmp_path):
    missing = tmp_path / "no-chromium"
    result = run_opens_a_page({**os.environ, ENV_VAR: str(missing)}, tmp_path)
    assert_one_line_failure(result, f"{ENV_VAR}={missing} is not an executable: point it at a Chromium, or unset it "
                                    "to use the one on PATH or Playwright's")


def test_with_no_chromium_to_find_or_install_make_tests_provisioning_says_so_and_the_test_fails_with_the_hint(tmp_path):
    env = nowhere_env(tmp_path)
    provision = subprocess.run([sys.executable, str(TESTS / "browser.py")], env=env, capture_output=True, text=True,
                               timeout=300)
    assert provision.returncode == 0, provision.stderr
    assert "apt-get is not on PATH" in provision.stderr
    assert "installing Playwright's chromium failed" in provision.stderr
    assert "none found or installed: the browser tests will fail" in provision.stderr
    assert not (tmp_path / "ms-playwright").exists() or not any((tmp_path / "ms-playwright").rglob("chrome"))
    assert_one_line_failure(run_opens_a_page(env, tmp_path), INSTALL_HINT)
