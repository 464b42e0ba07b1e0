"""The console served over HTTPS with the certificate ``linecal deploy certs`` issues from the line's CA: a client
that trusts the CA connects, every response says Strict-Transport-Security, the session cookie is Secure, and
plain HTTP on the same port gets nothing."""

from __future__ import annotations

import ssl
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from linecal.console.config import ConsoleConfig
from linecal.console.server import Console
from shared.bus import BusConfig
from shared.security import LineSecurity, make_line_security
from tests.console.conftest import USERS, make_accounts


@pytest.fixture
def made(tmp_path: Path) -> LineSecurity:
    return make_line_security("tls-line", ["g1"], tmp_path / "creds", router_host="localhost")


@pytest.fixture
def served(made: LineSecurity, router: str, results_dir: Path) -> Iterator[str]:
    cfg = ConsoleConfig(line="tls-line", port=0, bus=BusConfig(connect=[router]), results_dir=results_dir,
                        tls_cert_file=made.console_cert, tls_key_file=made.console_key)
    console = Console(cfg, make_accounts())
    try:
        url = console.start()
        yield url.replace("127.0.0.1", "localhost")
    finally:
        console.close()


def test_the_console_speaks_https_with_hsts_and_secure_cookies(served: str, made: LineSecurity) -> None:
    assert served.startswith("https://localhost:")
    trust = ssl.create_default_context(cafile=str(made.ca_file))
    with httpx.Client(base_url=served, verify=trust, timeout=30) as http:
        page = http.get("login")
        assert page.status_code == 200 and page.headers["strict-transport-security"] == "max-age=31536000"
        r = http.post("login", data={"user": "olga", "password": USERS["olga"][1]})
        assert r.status_code == 303
        cookie = r.headers["set-cookie"].lower()
        assert "secure" in cookie and "httponly" in cookie and "samesite=strict" in cookie
        assert http.get("api/me").json()["user"] == "olga"
    with httpx.Client(verify=True, timeout=30) as untrusting, pytest.raises(httpx.ConnectError):
        untrusting.get(served)  # a browser without the line's CA is warned, not fooled
    with httpx.Client(timeout=30) as plain, pytest.raises(httpx.HTTPError):
        plain.get(served.replace("https://", "http://"))  # no plain HTTP on the console's port
