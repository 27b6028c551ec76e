"""``setloc view``: a real process on a real bus serving the Foxglove WebSocket feed and the page's
endpoints while a pose publisher runs at 20 Hz."""

from __future__ import annotations

import json
import re
import socket
import time
import urllib.error
import urllib.request

import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from tests.foxglove_ws import FoxgloveClient

V = "car1"


def start_view(procs, *extra: str, vehicle: str = V, env: dict[str, str] | None = None):
    """Start ``setloc view`` on free ports (``env``: a clean environment plus this); (process, http
    port, Foxglove port)."""
    argv = ("-m", "deploy.cli", "view", "--vehicle", vehicle, "--port", "0", "--http-port", "0", *extra)
    view = procs.start(*argv, env=env, clean=env is not None)
    http = fox = None
    deadline = time.monotonic() + 30
    view.said = []  # what it printed before serving
    while (http is None or fox is None) and time.monotonic() < deadline:
        line = view.stdout.readline().decode()
        if not line:
            break
        view.said.append(line)
        if m := re.search(r"browser:\s+http://127\.0\.0\.1:(\d+)/", line):
            http = int(m.group(1))
        if m := re.search(r"Foxglove:\s+ws://127\.0\.0\.1:(\d+)", line):
            fox = int(m.group(1))
    assert http and fox, f"setloc view did not say where it serves:\n{procs.stop(view)}"
    return view, http, fox


def get(port: int, path: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def sse_frames(port: int, n: int, timeout: float = 10.0) -> list[dict]:
    frames = []
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/events?vehicle={V}", timeout=timeout) as r:
        for raw in r:
            line = raw.decode().strip()
            if line.startswith("data: "):
                frames.append(json.loads(line[6:]))
                if len(frames) >= n:
                    break
    return frames


def test_view_serves_foxglove_and_the_page(router, procs, wait_for):
    poser = procs.start(
        "tests/procs/poser.py", "--vehicle", V, "--set", "boxes=40", "--set", "exit_after_s=40"
    )
    view, http, fox = start_view(procs, "--duration", "60")

    # Foxglove: the domain channel is advertised, and its SceneUpdates come at the pose rate
    client = FoxgloveClient(f"ws://127.0.0.1:{fox}")
    try:
        assert client.wait_channels({f"/setloc/{V}/domain", f"/setloc/{V}/truth"}), client.channels.keys()
        assert client.channels[f"/setloc/{V}/domain"]["schemaName"] == "foxglove.SceneUpdate"
        client.subscribe([f"/setloc/{V}/domain"])
        got = client.receive(4.0)
    finally:
        client.close()
    updates = [SceneUpdate.FromString(p) for _, topic, _, p in got if topic == f"/setloc/{V}/domain"]
    span = got[-1][0] - got[0][0]
    rate = (len(updates) - 1) / span
    print(f"\n{len(updates)} SceneUpdates in {span:.2f} s: {rate:.1f} /s (poses at 20 /s)")
    assert 15.0 <= rate <= 25.0
    assert all(len(u.entities[0].cubes) == 40 for u in updates)

    # the page and its feed: every frame holds the domain (40 boxes ≤ --max-boxes) and the truth
    status, body = get(http, "/")
    assert status == 200 and b"setloc view" in body and b"/view.js" in body
    assert b"http://" not in body and b"https://" not in body  # nothing loaded from elsewhere
    status, js = get(http, "/view.js")
    assert status == 200 and b"EventSource" in js and b"http://" not in js and b"https://" not in js
    frames = sse_frames(http, 10)
    assert [f["vehicle"] for f in frames] == [V] * 10
    assert all(len(f["boxes"]) == 40 and f["mode"] == "robust" and f["truth"] is not None for f in frames)
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    t = json.loads(get(http, "/stats.json")[1])
    assert t["vehicles"] == [V] and t["frames"] > 20 and t["modes"] == {V: "robust"}

    # bad requests: a clear answer, the server goes on
    assert get(http, "/../../etc/passwd")[0] == 404
    req = urllib.request.Request(f"http://127.0.0.1:{http}/stats", data=b"not json", method="POST")
    try:
        urllib.request.urlopen(req, timeout=5)
        raise AssertionError("a bad stats report was taken")
    except urllib.error.HTTPError as err:
        assert err.code == 400
    req = urllib.request.Request(f"http://127.0.0.1:{http}/stats", data=b'{"page": "p1", "fps": 20}')
    with urllib.request.urlopen(req, timeout=5) as r:
        assert r.status == 200
    assert json.loads(get(http, "/stats.json")[1])["pages"]["p1"]["fps"] == 20
    procs.stop(poser)
    out = procs.stop(view)
    assert "Traceback" not in out, out


def test_view_says_when_its_port_is_taken(router, procs):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        view = procs.start(
            "-m", "deploy.cli", "view", "--port", "0", "--http-port", str(port), "--duration", "5"
        )
        assert view.wait(timeout=30) == 1
        out = view.stdout.read().decode()
    assert f"cannot serve the page on 127.0.0.1:{port}" in out and "Traceback" not in out


def test_a_view_beyond_loopback_needs_a_token(procs):
    """Bound beyond loopback without a token (or with a weak one) the view refuses to start, says
    why and binds nothing; the rule itself, host by host."""
    from deploy.view_access import AccessError, beyond_loopback, check_token, foxglove_host

    for argv, said in (
        (("--host", "0.0.0.0"), "reaches beyond this machine"),
        (("--host", "0.0.0.0", "--token", "short"), "at least 16 characters"),
    ):
        view = procs.start(
            "-m", "deploy.cli", "view", "--port", "0", "--http-port", "0", *argv, env={}, clean=True
        )
        assert view.wait(timeout=30) == 2
        out = view.stdout.read().decode()
        assert said in out and "Traceback" not in out, out
    assert not any(map(beyond_loopback, ("127.0.0.1", "localhost", "::1", "127.0.0.2")))
    assert all(map(beyond_loopback, ("0.0.0.0", "::", "", "10.1.2.3")))
    assert len(check_token("0.0.0.0", "auto")) >= 16 and check_token("127.0.0.1", None) is None
    with pytest.raises(AccessError, match="characters"):
        check_token("127.0.0.1", "a;b" * 8)  # would break the cookie
    assert (
        foxglove_host("0.0.0.0", "x" * 16) == "127.0.0.1"
        and foxglove_host("127.0.0.1", "x" * 16) == "127.0.0.1"
    )


def test_the_page_admits_only_requests_with_its_token(router, procs):
    """With a token every request needs it: in the query (the printed address: the answer sets the
    cookie), as a bearer token, or as the cookie; without, or wrong, 401 and counted."""
    token = "t0ken-for-the-view-test"
    view, http, _ = start_view(procs, "--token", token, "--duration", "30")
    base = f"http://127.0.0.1:{http}"

    def ask(path: str, **headers: str) -> tuple[int, dict]:
        req = urllib.request.Request(base + path, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, dict(r.headers)
        except urllib.error.HTTPError as err:
            return err.code, dict(err.headers)

    for path in ("/", "/map.json", "/stats.json", "/events"):
        assert ask(path)[0] == 401, path
    assert ask("/?token=wrong-token-of-16-chars")[0] == 401
    status, headers = ask(f"/?token={token}")
    assert status == 200 and headers["Set-Cookie"].startswith(f"setloc_view_token={token};")
    assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    assert ask("/map.json", Cookie=f"setloc_view_token={token}")[0] == 200
    assert ask("/stats.json", Authorization=f"Bearer {token}")[0] == 200
    assert ask("/stats.json", Cookie="setloc_view_token=nope; other=1")[0] == 401
    req = urllib.request.Request(base + "/stats.json", headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        status, body = r.status, r.read()
    assert status == 200 and json.loads(body)["refused"] == 6
    assert any(f"/?token={token}" in line for line in view.said), view.said
    out = procs.stop(view)
    assert "Traceback" not in out, out
