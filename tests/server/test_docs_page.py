"""The API docs work without internet access: /docs (Swagger UI) and /redoc (ReDoc) rendered by a
real headless Chromium against a real `yolo3d serve` on localhost, with every host but 127.0.0.1
made unresolvable, and Chromium's own network log read back to check that everything the page
asked for came from the server.

Needs Debian's Chromium (`apt-get install -y chromium`): these tests fail, not skip, without it.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from yolo3d.server.app import create_app
from yolo3d.server.settings import Settings

CHROMIUM = "chromium"
# What only the JavaScript writes, from /openapi.json: the raw pages name no operation.
PAGES = {
    "/docs": (re.compile(r'class="opblock-summary-path" data-path="/v1/detect"'),
              {"/docs", "/openapi.json", "/docs/swagger-ui-bundle.js", "/docs/swagger-ui.css"}),
    "/redoc": (re.compile(r'http-verb post">post</span><span[^>]*>/v1/detect</span>'),
               {"/redoc", "/openapi.json", "/redoc/redoc.standalone.js"}),
}


def _chromium() -> str:
    """The Chromium executable; a failure naming the apt command where there is none."""
    found = shutil.which(CHROMIUM)
    if found is None:
        pytest.fail(f"{CHROMIUM} not found: these tests render the API docs in a headless "
                    "Chromium; install it with `apt-get install -y chromium` (Debian)")
    return found


def _render(url: str, tmp_path: Path) -> tuple[str, list[dict]]:
    """Load `url` in headless Chromium and let its scripts run -> (the DOM after them, the
    URL requests of Chromium's network log: each event's params)."""
    netlog = tmp_path / "netlog.json"
    host = urlsplit(url).hostname
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--no-default-browser-check", "--disable-extensions",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}",
           # Offline whatever this machine can reach: any other host fails to resolve.
           f"--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE {host}",
           f"--log-net-log={netlog}",
           # Virtual time waits for the page's fetches and scripts, then --dump-dom prints it.
           "--virtual-time-budget=20000", "--dump-dom", url]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, f"chromium exited with {run.returncode}:\n{run.stderr[-3000:]}"
    log = json.loads(netlog.read_text())
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    requests = [e["params"] for e in log["events"]
                if e["type"] == start and "url" in e.get("params", {})]
    return run.stdout, requests


@pytest.mark.parametrize("page", sorted(PAGES))
def test_the_docs_render_offline(page, server_url, tmp_path):
    rendered, want = PAGES[page]
    dom, requests = _render(server_url + page, tmp_path)
    assert rendered.search(dom), f"{page} did not render /v1/detect; its DOM:\n{dom[-3000:]}"
    # The page's own requests, not those Chromium makes for itself (its updater, its sign-in,
    # its autofill): the page's load, and every request the page initiated.
    of_page = [r for r in requests
               if r.get("request_type") == "main frame" or r.get("initiator") == server_url]
    assert want <= {urlsplit(r["url"]).path for r in of_page}, (want, requests)
    left = [r["url"] for r in of_page if not r["url"].startswith(server_url + "/")]
    assert not left, f"{page} asked for files from elsewhere: {left}"


class _Links(HTMLParser):
    """Every src and href of an HTML page, in `links`."""

    def __init__(self):
        super().__init__()
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.links += [value for name, value in attrs if name in ("src", "href") and value]


@pytest.mark.parametrize("page", sorted(PAGES))
def test_the_docs_pages_link_only_files_of_the_app(page):
    """Without a browser: each file a docs page links is a path of the app, answered 200."""
    import asyncio

    async def fetch() -> tuple[str, dict[str, int]]:
        transport = httpx.ASGITransport(app=create_app(Settings()))
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
            html = (await c.get(page)).text
            parser = _Links()
            parser.feed(html)
            return html, {link: (await c.get(link)).status_code for link in parser.links}

    html, links = asyncio.run(fetch())
    assert links and all(link.startswith("/") and not link.startswith("//") for link in links), \
        links
    assert set(links.values()) == {200}, links
    assert "http://" not in html and "https://" not in html
