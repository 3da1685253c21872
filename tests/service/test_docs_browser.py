"""``/docs`` and ``/redoc`` render in a real headless Chromium with every host but loopback
unreachable: their assets come from the app, not from a CDN."""

import shutil
import socket
import subprocess
import sys
import time

import httpx
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium installed (Debian: "
                                                         "apt-get install chromium)")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("docs")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "--port", str(port),
                             "--model-dir", str(root / "models"), "--job-dir",
                             str(root / "jobs"), "--log-level", "warning"])
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/v2/health/live", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        yield url
    finally:
        proc.terminate()
        proc.wait(20)


def rendered_dom(url: str, tmp_path) -> str:
    """The DOM after the page's scripts ran, with any host but 127.0.0.1 unresolvable."""
    out = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path}",
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
         "--virtual-time-budget=15000", "--dump-dom", url],
        capture_output=True, text=True, timeout=120)
    return out.stdout


def test_swagger_ui_renders_offline(server, tmp_path):
    dom = rendered_dom(f"{server}/docs", tmp_path)
    assert "swagger-ui" in dom
    assert "opblock" in dom and "/models/{model_id}/detect" in dom  # operations drawn by JS
    assert "cdn.jsdelivr" not in dom


def test_redoc_renders_offline(server, tmp_path):
    dom = rendered_dom(f"{server}/redoc", tmp_path)
    assert "redoc-wrap" in dom or "api-content" in dom  # drawn by redoc.standalone.js
    assert "Create a product model" in dom
    assert "fonts.googleapis" not in dom
