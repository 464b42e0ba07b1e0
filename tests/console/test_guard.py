"""What every request to the console goes through: its Host (DNS rebinding), its Origin (another site's page),
its size; and the security headers on every response (no framing, only the console's own scripts)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from starlette.testclient import TestClient

from linecal.console.guard import CSP, default_hosts
from tests.console.conftest import Commands

ACTION = {"X-Linecal-Console": "1"}
HOME = {"command": "home"}


def test_a_command_from_another_sites_page_is_refused(make_client: Callable[..., TestClient],
                                                       commands: Commands) -> None:
    c = make_client("emil")
    url = "/api/station/g1/command"
    for origin in ("http://evil.example", "null", "https://127.0.0.1:8080", "http://127.0.0.1:8081",
                   "http://127.0.0.1.evil.example:8080"):
        r = c.post(url, json=HOME, headers={**ACTION, "Origin": origin})
        assert r.status_code == 403 and "another site" in r.text, origin
    r = c.post(url, json=HOME, headers={**ACTION, "Sec-Fetch-Site": "cross-site"})
    assert r.status_code == 403
    assert c.post("/logout", headers={"Origin": "http://evil.example"}).status_code == 403
    assert commands.sent == []
    # the console's own page: same origin (the browser says so, or says nothing)
    assert c.post(url, json=HOME, headers={**ACTION, "Origin": "http://127.0.0.1:8080",
                                           "Sec-Fetch-Site": "same-origin"}).status_code == 200
    assert c.post(url, json=HOME, headers=ACTION).status_code == 200
    assert len(commands.sent) == 2


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8080", "127.0.0.1.nip.io:8080", "", "[::2]:8080"])
def test_a_request_under_another_host_name_is_not_served(make_client: Callable[..., TestClient],
                                                         commands: Commands, host: str) -> None:
    c = make_client("emil")
    # DNS rebinding: a page of evil.example whose name now points at the console, same origin for the browser
    r = c.post("/api/station/g1/command", json=HOME, headers={**ACTION, "Host": host, "Origin": f"http://{host}"})
    assert r.status_code == 421 and "this console answers to" in r.text
    assert c.get("/api/line", headers={"Host": host}).status_code == 421
    assert commands.sent == []


def test_allowed_hosts_are_the_bound_names_or_the_configured_ones(make_client: Callable[..., TestClient]) -> None:
    assert default_hosts("127.0.0.1") == ["127.0.0.1", "::1", "localhost"]
    assert "192.0.2.7" in default_hosts("192.0.2.7") and "localhost" not in default_hosts("192.0.2.7")
    everywhere = default_hosts("0.0.0.0")
    assert "localhost" in everywhere and "0.0.0.0" not in everywhere and len(everywhere) > 3  # this machine's names
    for name in ("localhost:8080", "[::1]:8080", "LOCALHOST"):
        assert make_client("vera").get("/api/line", headers={"Host": name}).status_code == 200, name
    c = make_client("vera", allowed_hosts=["console.line-a.example"], base_url="http://console.line-a.example:8080")
    assert c.get("/api/line").status_code == 200
    assert c.get("/api/line", headers={"Host": "127.0.0.1:8080"}).status_code == 421  # not in the list given


def _headers(r: Any) -> dict[str, str]:
    return {k.lower(): v for k, v in r.headers.items()}


def test_every_response_forbids_framing_and_foreign_scripts(make_client: Callable[..., TestClient]) -> None:
    c = make_client()
    for r in (c.get("/login"), c.get("/static/style.css"), c.get("/api/line"), c.get("/", follow_redirects=False),
              c.get("/api/line", headers={"Host": "evil.example"}), make_client("vera").get("/"),
              make_client("vera").get("/files/SN-1/none/x.csv")):
        h = _headers(r)
        assert h["content-security-policy"] == CSP and "frame-ancestors 'none'" in CSP
        assert "script-src 'self'" in CSP and "unsafe-inline" not in CSP
        assert h["x-frame-options"] == "DENY" and h["x-content-type-options"] == "nosniff"
        assert h["referrer-policy"] == "same-origin"
        assert "strict-transport-security" not in h  # plain HTTP on loopback: no HSTS
    tls = make_client(tls_cert_file="/etc/linecal/console-https.pem", tls_key_file="/etc/linecal/console-https.key",
                      base_url="https://127.0.0.1:8080")
    assert _headers(tls.get("/login"))["strict-transport-security"] == "max-age=31536000"


def test_a_request_body_over_the_limit_is_refused_before_it_is_read(make_client: Callable[..., TestClient],
                                                                    commands: Commands) -> None:
    c = make_client("emil", max_request_bytes=4096)
    big = {"command": "start", "serials": {"0": "SN-1"}, "pad": "x" * 5000}
    r = c.post("/api/station/g1/command", json=big, headers=ACTION)
    assert r.status_code == 413 and "over 4096 bytes" in r.text

    def chunks() -> Any:  # no Content-Length: counted as it comes
        for _ in range(10):
            yield b"x" * 1000
    assert c.post("/api/validate", content=chunks(), headers=ACTION).status_code == 413
    assert c.post("/login", content=b"user=" + b"x" * 5000).status_code == 413
    assert commands.sent == []
