"""Who may see ``setloc view``: loopback is the host's own; anything wider needs a token.

The view shows every vehicle's position, live. Bound to loopback (the default) only the host's own
users reach it. Bound to any other address (``--host 0.0.0.0``, a LAN address, a name resolving to
one) it refuses to start without a token (``--token``, or ``SETLOC_VIEW_TOKEN``; ``auto`` draws
one), and then every request of the page needs it: as ``?token=…`` (the page's address as printed:
the answer sets a same-site, HTTP-only cookie, which the page's own requests then carry), as
``Authorization: Bearer …``, or as that cookie. Foxglove's WebSocket protocol has no way for a
client to prove anything, so the Foxglove server then stays on loopback (reach it through an SSH
tunnel). The page travels in clear HTTP: on a network one does not trust, put it behind TLS.
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
import socket
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs

COOKIE = "setloc_view_token"
MIN_TOKEN_CHARS = 16
TOKEN_CHARS = re.compile(rf"[A-Za-z0-9._~-]{{{MIN_TOKEN_CHARS},}}")
LOOPBACK = "127.0.0.1"


class AccessError(ValueError):
    """A view that would be open to others without a token, or a token too weak to keep them out."""


def beyond_loopback(host: str) -> bool:
    """Does ``host`` reach past this machine? True for a wildcard (``0.0.0.0``, ``::``, ``""``), any
    non-loopback address, and a name that resolves to one (or that does not resolve: it cannot be
    shown to stay on this host)."""
    if host in ("", "*"):
        return True
    try:
        infos = socket.getaddrinfo(host, None)
    except (OSError, UnicodeError):
        return True
    for *_, sockaddr in infos:
        addr = ipaddress.ip_address(sockaddr[0].split("%")[0])
        if not addr.is_loopback:
            return True
    return False


def check_token(host: str, token: str | None) -> str | None:
    """The token the view is served with (``auto``: a new random one), or None on loopback without
    one; :class:`AccessError` for a host beyond loopback without a token, or a short token."""
    if token == "auto":
        token = secrets.token_urlsafe(24)
    if token is None or token == "":
        if beyond_loopback(host):
            raise AccessError(
                f"--host {host or '(all)'} reaches beyond this machine, and the view shows every vehicle's "
                "position: give a token (--token T, or SETLOC_VIEW_TOKEN=T; --token auto draws one), or "
                f"keep the default --host {LOOPBACK}"
            )
        return None
    if not TOKEN_CHARS.fullmatch(token):
        raise AccessError(
            f"a view token needs at least {MIN_TOKEN_CHARS} characters, each a letter, a digit or one "
            "of . _ ~ - (it travels in an address and a cookie; --token auto draws one)"
        )
    return token


def foxglove_host(host: str, token: str | None) -> str:
    """Where the Foxglove server listens: on ``host``, unless that reaches beyond loopback (its
    protocol cannot check a token): then on loopback."""
    return LOOPBACK if token is not None and beyond_loopback(host) else host


class Gate:
    """The page's door: :meth:`admits` one request by its query and headers."""

    def __init__(self, token: str | None) -> None:
        self.token = token
        self.refused = 0

    def admits(self, query: str, headers) -> tuple[bool, bool]:
        """(admitted, the answer should set the cookie: the token came in the query)."""
        if self.token is None:
            return True, False
        given = parse_qs(query).get("token", [])
        if given and self._same(given[0]):
            return True, True
        auth = headers.get("Authorization", "")
        if auth.startswith("Bearer ") and self._same(auth[7:].strip()):
            return True, False
        try:
            jar = SimpleCookie(headers.get("Cookie", ""))
        except CookieError:
            jar = SimpleCookie()
        if COOKIE in jar and self._same(jar[COOKIE].value):
            return True, False
        self.refused += 1
        return False, False

    def cookie(self) -> str:
        """The Set-Cookie header's value that lets the page's own requests in."""
        return f"{COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"

    def _same(self, value: str) -> bool:
        assert self.token is not None
        return hmac.compare_digest(value.encode(), self.token.encode())
