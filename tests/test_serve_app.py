"""The web application of ``cocarry serve`` (cocarry.serve.app) with the real hub: pages, the
JSON API, the experimenter's page, the game socket and every kind of bad input, which must get
a clear error or a closed socket while the server keeps serving everyone else; and the
``cocarry serve`` process itself: bad options, and a SIGKILL that loses no finished record."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import httpx2 as httpx
import pytest
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from cocarry.data.episode import load_episode
from cocarry.serve.app import (
    CLOSE_POLICY,
    CLOSE_REPLACED,
    CLOSE_TOO_BIG,
    Limits,
    MessageError,
    ServeConfig,
    TokenBucket,
    make_app,
    parse_client_message,
)
from cocarry.serve.store import DB_FILE, Store

SECRET = "admin-secret-for-tests"
PROTOCOL = Path(str(resources.files("cocarry") / "studies" / "turing.yaml"))


def _config(out: Path, **kw) -> ServeConfig:
    kw.setdefault("robots", ("idle", "follower"))
    kw.setdefault("admin_secret", SECRET)
    kw.setdefault("countdown_s", 0.2)
    kw.setdefault("outcome_s", 0.2)
    return ServeConfig(out=out, **kw)


@pytest.fixture
def client(tmp_path):
    with TestClient(make_app(_config(tmp_path / "out"))) as c:
        yield c


def _room(client: TestClient, **body) -> dict:
    body.setdefault("kind", "play")
    r = client.post("/api/rooms", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def _token(link: str) -> str:
    assert link.startswith("/r/")
    return link.removeprefix("/r/")


def _until(ws, kind: str, limit: int = 2000) -> dict:
    """The next message of type ``kind`` (others skipped; errors fail the test)."""
    for _ in range(limit):
        msg = ws.receive_json()
        if msg["type"] == kind:
            return msg
        assert msg["type"] != "error" or kind == "error", msg
    raise AssertionError(f"no {kind} message in {limit}")


def _closed_with(ws) -> int:
    """Read until the server closes the socket; its close code."""
    with pytest.raises(WebSocketDisconnect) as info:
        for _ in range(10_000):
            ws.receive_json()
    return info.value.code


# -- pages and the JSON API -----------------------------------------------------------------


def test_pages_config_and_security_headers(client):
    assert client.get("/healthz").text == "ok"
    config = client.get("/api/config").json()
    assert config["robots"] == ["idle", "follower"]
    assert "train" in config["map_sets"] and "unseen" in config["map_sets"]
    lobby = client.get("/")
    assert lobby.status_code == 200 and "text/html" in lobby.headers["content-type"]
    assert "lobby.js" in lobby.text
    for name in ("style.css", "game.js", "lobby.js"):
        assert client.get(f"/static/{name}").status_code == 200
    csp = lobby.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert lobby.headers["referrer-policy"] == "no-referrer"
    assert lobby.headers["x-content-type-options"] == "nosniff"


def test_a_room_gives_links_that_open_the_game_page_and_nothing_else_does(client):
    room = _room(client, robot="follower", map_set="unseen")
    assert set(room["links"]) == {"human"}
    page = client.get(room["links"]["human"])
    assert page.status_code == 200 and "game.js" in page.text
    assert page.headers["cache-control"] == "no-store"
    pair = _room(client, kind="pair")
    assert set(pair["links"]) == {"human", "robot"}
    assert pair["links"]["human"] != pair["links"]["robot"]
    for link in pair["links"].values():
        assert client.get(link).status_code == 200
    token = _token(pair["links"]["human"])
    for bad in ("nope", token[:-1], token + "x", "%2e%2e", "a" * 300):
        r = client.get(f"/r/{bad}")
        assert r.status_code == 404 and "does not open a seat" in r.text


@pytest.mark.parametrize(
    "body, status, message",
    [
        ({"kind": "play", "robot": "vrnn"}, 400, "robot 'vrnn' is not offered here"),
        ({"kind": "play", "robot": "os:system"}, 400, "is not offered here"),
        ({"kind": "study"}, 400, 'kind must be "play" or "pair"'),
        ({"kind": ["play"]}, 400, 'kind must be "play" or "pair"'),
        ({}, 400, 'kind must be "play" or "pair"'),
        ({"kind": "pair", "robot": "idle"}, 400, "a pair room has no robot"),
        ({"kind": "play", "map_set": "../../etc"}, 400, "map set '../../etc' is not offered"),
        ({"kind": "play", "map_set": 3}, 400, "map_set must be a non-empty string"),
        ({"kind": "play", "extra": 1}, 400, "unexpected field(s) extra"),
        ([1, 2], 400, "request body must be a JSON object"),
    ],
)
def test_bad_room_requests_get_a_clear_400(client, body, status, message):
    r = client.post("/api/rooms", json=body)
    assert r.status_code == status
    assert message in r.json()["error"]
    assert client.get("/healthz").text == "ok"


def test_room_requests_that_are_not_json_or_too_big(client):
    r = client.post("/api/rooms", content=b"{kind: play", headers={"content-type": "text/plain"})
    assert r.status_code == 400 and "JSON object" in r.json()["error"]
    r = client.post("/api/rooms", content=b'{"kind": NaN}')
    assert r.status_code == 400
    r = client.post("/api/rooms", content=b'{"kind": "play", "pad": "' + b"x" * 10_000 + b'"}')
    assert r.status_code == 413 and "4096-byte limit" in r.json()["error"]
    assert _room(client)["room"]


def test_one_address_creates_a_bounded_number_of_rooms(tmp_path):
    config = _config(tmp_path / "out", limits=Limits(rooms_per_minute=3))
    with TestClient(make_app(config)) as client:
        for _ in range(3):
            _room(client)
        r = client.post("/api/rooms", json={"kind": "play"})
        assert r.status_code == 429 and "too many new rooms" in r.json()["error"]
        assert client.get("/healthz").text == "ok"


def test_the_content_security_policy_names_only_a_well_formed_host(client):
    csp = client.get("/", headers={"host": "127.0.0.1:8000"}).headers["content-security-policy"]
    assert "connect-src 'self' ws://127.0.0.1:8000 wss://127.0.0.1:8000;" in csp
    csp = client.get("/", headers={"host": "evil; script-src *"}).headers["content-security-policy"]
    assert "connect-src 'self';" in csp and "script-src" not in csp


# -- the game socket ------------------------------------------------------------------------


def test_hello_arrives_and_inputs_move_the_table(client):
    room = _room(client, robot="idle")
    with client.websocket_connect(f"/ws/{_token(room['links']['human'])}") as ws:
        hello = _until(ws, "hello")
        assert hello["role"] == "human" and hello["kind"] == "play"
        assert hello["room"] == room["room"]
        scene = hello["scene"]
        for key in ("window", "goal", "obstacles", "obstacle_sizes", "table_init"):
            assert key in scene
        assert math.isclose(hello["dt"], 1 / 30, rel_tol=1e-6)
        start = scene["table_init"]
        ws.send_json({"type": "ready"})
        countdown = _until(ws, "state")
        assert countdown["step"] == 0 and countdown["pose"] == start and "countdown" in countdown
        # the robot end is idle: pushing the human end along x must move the table along x
        dx = 1.0 if scene["goal"][0] >= start[0] else -1.0
        seq, acked, state = 0, [], countdown
        for _ in range(200):
            seq += 1
            ws.send_json({"type": "input", "seq": seq, "force": [dx, 0.0]})
            state = _until(ws, "state")
            acked.append(state["ack"])
            if state["step"] >= 30:
                break
        assert state["step"] >= 30, state
        assert acked == sorted(acked) and 0 < acked[-1] <= seq  # acks follow the inputs
        moved = (state["pose"][0] - start[0]) * dx
        assert moved > 1.0, (state, start)
        assert all(math.isfinite(v) for v in state["pose"])


def _ping_works(ws) -> None:
    ws.send_json({"type": "ping", "t": 12.5})
    assert _until(ws, "pong")["t"] == 12.5


@pytest.mark.parametrize(
    "frame, message",
    [
        ("{not json", "not valid JSON"),
        ('{"type": "input", "seq": 1, "force": [NaN, 0]}', "must be finite"),
        ('{"type": "input", "seq": 1, "force": [1e999, 0]}', "finite"),
        ('{"type": "input", "seq": 1, "force": [1.5, 0]}', "in [-1, 1]"),
        ('{"type": "input", "seq": 1, "force": [0]}', "two numbers"),
        ('{"type": "input", "seq": 1, "force": ["1", 0]}', "must be a number"),
        ('{"type": "input", "seq": -1, "force": [0, 0]}', "seq must be"),
        ('{"type": "input", "seq": true, "force": [0, 0]}', "seq must be"),
        ('{"type": "input", "force": [0, 0]}', "missing field(s) seq"),
        ('{"type": "input", "seq": 1, "force": [0, 0], "x": 1}', "unexpected field(s) x"),
        ('{"type": "teleport", "pose": [0, 0, 0]}', "unknown message type 'teleport'"),
        ('{"kind": "input"}', "unknown message type"),
        ("[1, 2, 3]", "must be a JSON object"),
        ('"hello"', "must be a JSON object"),
        ('{"type": "ping", "t": Infinity}', "must be finite"),
        ('{"type": "answer", "partner": "human", "likert": {}}', "runs no study"),
        ("[" * 2000 + "]" * 2000, "JSON"),  # nested deeper than the parser goes
    ],
)
def test_each_bad_message_gets_an_error_and_the_socket_keeps_working(client, frame, message):
    room = _room(client)
    with client.websocket_connect(f"/ws/{_token(room['links']['human'])}") as ws:
        _until(ws, "hello")
        ws.send_text(frame)
        error = _until(ws, "error")
        assert message in error["message"]
        _ping_works(ws)


def test_huge_and_binary_frames_close_the_socket_but_not_the_server(client):
    room = _room(client, kind="pair")
    human, robot = (_token(room["links"][r]) for r in ("human", "robot"))
    with client.websocket_connect(f"/ws/{robot}") as other:
        _until(other, "hello")
        with client.websocket_connect(f"/ws/{human}") as ws:
            _until(ws, "hello")
            ws.send_text('{"type": "ping", "t": 1, "pad": "' + "x" * 5000 + '"}')
            error = _until(ws, "error")
            assert "over the 4096-byte limit" in error["message"]
            assert _closed_with(ws) == CLOSE_TOO_BIG
        _ping_works(other)
        with client.websocket_connect(f"/ws/{human}") as ws:  # the link still works
            _until(ws, "hello")
            ws.send_bytes(b'{"type": "ping", "t": 1}')
            assert "text frames" in _until(ws, "error")["message"]
            assert _closed_with(ws) == CLOSE_POLICY
        _ping_works(other)


def test_a_flood_closes_the_socket_with_1008_and_others_keep_playing(client):
    a = _room(client)
    b = _room(client)
    with client.websocket_connect(f"/ws/{_token(b['links']['human'])}") as other:
        _until(other, "hello")
        with client.websocket_connect(f"/ws/{_token(a['links']['human'])}") as ws:
            _until(ws, "hello")
            for i in range(400):
                ws.send_json({"type": "ping", "t": i})
            messages = []
            with pytest.raises(WebSocketDisconnect) as info:
                for _ in range(2000):
                    messages.append(ws.receive_json())
            assert info.value.code == CLOSE_POLICY
            pongs = [m for m in messages if m["type"] == "pong"]
            assert 100 <= len(pongs) < 400
            assert any(m["type"] == "error" and "too many" in m["message"] for m in messages)
        _ping_works(other)


def test_too_many_bad_messages_close_the_socket(client):
    room = _room(client)
    with client.websocket_connect(f"/ws/{_token(room['links']['human'])}") as ws:
        _until(ws, "hello")
        for _ in range(Limits.bad_messages + 1):
            ws.send_text("{")
        assert _closed_with(ws) == CLOSE_POLICY


def test_a_second_window_on_the_same_link_takes_the_seat(client):
    room = _room(client)
    token = _token(room["links"]["human"])
    with client.websocket_connect(f"/ws/{token}") as old:
        _until(old, "hello")
        with client.websocket_connect(f"/ws/{token}") as new:
            _until(new, "hello")
            assert "another window" in _until(old, "error")["message"]
            assert _closed_with(old) == CLOSE_REPLACED
            _ping_works(new)


def test_a_dropped_person_pauses_the_pair_and_reconnecting_resumes_it(client):
    room = _room(client, kind="pair")
    human, robot = (_token(room["links"][r]) for r in ("human", "robot"))
    with client.websocket_connect(f"/ws/{human}") as a:
        _until(a, "hello")
        with client.websocket_connect(f"/ws/{robot}") as b:
            _until(b, "hello")
            a.send_json({"type": "ready"})
            b.send_json({"type": "ready"})
            while _until(a, "state")["step"] < 5:
                pass
        assert _until(a, "paused")["reason"]
        with client.websocket_connect(f"/ws/{robot}") as b:
            _until(b, "hello")
            _until(a, "resumed")
            step = _until(a, "state")["step"]
            assert _until(a, "state")["step"] > step


def test_an_unknown_token_gets_an_error_and_a_closed_socket(client):
    for token in ("unknown", "x" * 500, "..%2F..%2Fetc"):
        with client.websocket_connect(f"/ws/{token}") as ws:
            msg = ws.receive_json()
            assert msg["type"] == "error" and "opens no seat" in msg["message"]
            assert _closed_with(ws) == CLOSE_POLICY
    assert client.get("/healthz").text == "ok"


# -- the message checks on their own --------------------------------------------------------


def test_parse_client_message_normalises_good_messages():
    assert parse_client_message('{"type":"input","seq":7,"force":[1,-0.5]}') == {
        "type": "input",
        "seq": 7,
        "force": (1.0, -0.5),
    }
    assert parse_client_message('{"type":"ready"}') == {"type": "ready"}
    assert parse_client_message('{"type":"ping","t":3}') == {"type": "ping", "t": 3.0}
    likert = {"fluent": 7, "trust": 5}
    msg = parse_client_message(
        '{"type":"answer","partner":"robot","likert":{"fluent":7,"trust":1}}', likert=likert
    )
    assert msg == {"type": "answer", "partner": "robot", "likert": {"fluent": 7, "trust": 1}}


@pytest.mark.parametrize(
    "frame, message",
    [
        ('{"type":"answer","partner":"alien","likert":{"fluent":1}}', "partner must be"),
        ('{"type":"answer","partner":"human","likert":{"fluent":8}}', "integer in 1..7"),
        ('{"type":"answer","partner":"human","likert":{"fluent":0}}', "integer in 1..7"),
        ('{"type":"answer","partner":"human","likert":{"fluent":2.5}}', "integer in 1..7"),
        ('{"type":"answer","partner":"human","likert":{}}', "exactly the study's items"),
        ('{"type":"answer","partner":"human","likert":{"fluent":1,"x":1}}', "exactly"),
        ('{"type":"answer","partner":"human","likert":[1]}', "must be an object"),
    ],
)
def test_answers_must_rate_exactly_the_studys_items(frame, message):
    with pytest.raises(MessageError, match=message.replace("[", r"\[").replace(".", r"\.")):
        parse_client_message(frame, likert={"fluent": 7})


def test_token_bucket_allows_the_rate_and_refuses_beyond():
    now = [0.0]
    bucket = TokenBucket(120.0, 120.0, clock=lambda: now[0])
    assert sum(bucket.take() for _ in range(200)) == 120
    now[0] += 0.5
    assert sum(bucket.take() for _ in range(200)) == 60
    for _ in range(300):  # a steady 100 per second is always allowed
        now[0] += 0.01
        assert bucket.take()


# -- the experimenter's page, downloads and study links ------------------------------------


def test_admin_needs_the_secret(client):
    assert client.get("/admin").status_code == 403
    assert client.get("/admin?secret=wrong").status_code == 403
    assert client.get("/admin", headers={"X-Admin-Secret": SECRET[:-1]}).status_code == 403
    assert "admin secret" in client.get("/admin").json()["error"]
    page = client.get(f"/admin?secret={SECRET}")
    assert page.status_code == 200 and "Experimenter" in page.text
    data = client.get("/admin?format=json", headers={"X-Admin-Secret": SECRET}).json()
    assert set(data) == {"progress", "episodes"}


def test_downloads_stay_inside_the_output_directory(tmp_path):
    out = tmp_path / "out"
    (out / "pair").mkdir(parents=True)
    (out / "pair" / "ep-000.npz").write_bytes(b"episode bytes")
    (out / ".hidden").write_text("no")
    (tmp_path / "secret.txt").write_text("outside")
    os.symlink(tmp_path / "secret.txt", out / "link.txt")
    with TestClient(make_app(_config(out))) as client:
        h = {"X-Admin-Secret": SECRET}
        r = client.get("/admin/download/pair/ep-000.npz", headers=h)
        assert r.status_code == 200 and r.content == b"episode bytes"
        assert client.get("/admin/download/pair/ep-000.npz").status_code == 403
        for bad in (
            "../secret.txt",
            "pair/../../secret.txt",
            "%2e%2e/secret.txt",
            "..%2Fsecret.txt",
            "%2Fetc%2Fpasswd",
            "/etc/passwd",
            "link.txt",
            ".hidden",
            DB_FILE,
            f"{DB_FILE}-wal",
            "pair",
            "pair/missing.npz",
            "pair\\..\\..\\secret.txt",
        ):
            r = client.get(f"/admin/download/{bad}", headers=h)
            assert r.status_code == 404, bad
            assert b"outside" not in r.content
        assert client.get("/healthz").text == "ok"


def test_study_links_need_the_secret_and_a_protocol(tmp_path, client):
    r = client.post("/api/study/participants", json={"participant": "p01"})
    assert r.status_code == 403
    r = client.post(
        "/api/study/participants", json={"participant": "p01"}, headers={"X-Admin-Secret": SECRET}
    )
    assert r.status_code == 400 and "--protocol" in r.json()["error"]
    with TestClient(make_app(_config(tmp_path / "study", protocol=PROTOCOL))) as study:
        h = {"X-Admin-Secret": SECRET}
        first = study.post("/api/study/participants", json={"participant": "p01"}, headers=h)
        assert first.status_code == 200
        again = study.post("/api/study/participants", json={"participant": "p01"}, headers=h)
        assert again.json()["link"] == first.json()["link"]
        other = study.post("/api/study/participants", json={"participant": "p02"}, headers=h)
        assert other.json()["link"] != first.json()["link"]
        assert study.get(first.json()["link"]).status_code == 200
        for bad in ({"participant": "../p03"}, {"participant": ""}, {"participant": 3}, {}):
            r = study.post("/api/study/participants", json=bad, headers=h)
            assert r.status_code == 400, bad
        r = study.post(
            "/api/study/participants", json={"participant": "p04"}, headers={"X-Admin-Secret": "x"}
        )
        assert r.status_code == 403
        # the experimenter page's forms make the same links
        page = study.post(f"/admin?secret={SECRET}", data={"participant": "p01"})
        assert page.status_code == 200
        assert f"http://testserver{first.json()['link']}" in page.text
        page = study.post(f"/admin?secret={SECRET}", data={"confederate": "conf1"})
        marker = 'Link for confederate conf1: <a href="http://testserver'
        assert page.status_code == 200 and marker in page.text
        link = page.text.split(marker)[1].split('"')[0]
        assert link.startswith("/r/") and link != first.json()["link"]
        assert study.get(link).status_code == 200
        for bad in ({"participant": "../x"}, {"other": "p01"}, {"participant": ["a", "b"]}):
            page = study.post(f"/admin?secret={SECRET}", data=bad)
            assert page.status_code == 400 and "Refused:" in page.text, bad
        assert study.post("/admin?secret=wrong", data={"participant": "p09"}).status_code == 403
        listed = study.get(f"/admin?secret={SECRET}").text
        assert "p01" in listed and "p02" in listed and "conf1" in listed
        assert "p09" not in listed


def test_bad_configurations_are_refused_before_serving(tmp_path):
    with pytest.raises(ValueError, match="--robots"):
        make_app(_config(tmp_path, robots=("no-such-partner",)))
    with pytest.raises(ValueError, match="--robots"):
        make_app(_config(tmp_path, robots=()))
    with pytest.raises(ValueError, match="--admin-secret"):
        make_app(_config(tmp_path, admin_secret="short"))
    with pytest.raises(ValueError, match="missing.yaml"):
        make_app(_config(tmp_path, protocol=tmp_path / "missing.yaml"))


# -- the process: bad options, SIGKILL and restart ------------------------------------------


def _cocarry(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cocarry.ui.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        **kw,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robots", "no-such-partner"], "--robots"),
        (["--robots", "idle,,follower"], "--robots"),
        (["--port", "99999"], "--port"),
        (["--port", "http"], "--port"),
        (["--seed", "-1"], "--seed"),
        (["--admin-secret", "x"], "--admin-secret"),
        (["--protocol", "missing.yaml"], "missing.yaml"),
        (["--host", "no.such.host.invalid"], "--host"),
    ],
)
def test_bad_options_exit_2_with_one_line(tmp_path, args, message):
    proc = _cocarry("serve", "--out", str(tmp_path / "out"), *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr
    assert message in lines[-1]


def test_a_bad_output_directory_or_database_is_a_one_line_error(tmp_path):
    (tmp_path / "file").write_text("x")
    proc = _cocarry("serve", "--out", str(tmp_path / "file"), "--port", "0")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--out" in proc.stderr and "not a directory" in proc.stderr
    out = tmp_path / "out"
    out.mkdir()
    (out / DB_FILE).write_bytes(b"not a database at all " * 64)
    proc = _cocarry("serve", "--out", str(out), "--port", "0")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"cocarry serve: error: {out / DB_FILE}: not a cocarry serve database "
        "(file is not a database)"
    ]


def test_a_taken_port_is_a_one_line_error(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        proc = _cocarry("serve", "--out", str(tmp_path / "out"), "--port", str(port))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"cocarry serve: error: cannot listen on 127.0.0.1:{port}: Address already in use"
    ]


def _start(out: Path, port: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "cocarry.ui.cli", "serve", "--out", str(out), "--port", str(port)]
        + ["--robots", "idle,follower", "--admin-secret", SECRET, "--protocol", str(PROTOCOL)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read() if proc.stderr else "server died")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).text == "ok":
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("server did not start")


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.mark.slow
def test_sigkill_and_restart_keep_links_and_finished_episodes(tmp_path):
    from websockets.sync.client import connect

    out = tmp_path / "out"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    h = {"X-Admin-Secret": SECRET}
    proc = _start(out, port)
    try:
        first = proc.stdout.readline() if proc.stdout else ""
        assert first.startswith(f"cocarry serve: lobby {base}/")
        room = httpx.post(f"{base}/api/rooms", json={"kind": "play", "robot": "idle"}).json()
        link = httpx.post(
            f"{base}/api/study/participants", json={"participant": "p07"}, headers=h
        ).json()["link"]
        # play one episode to its end: push straight into the wall
        with connect(f"ws://127.0.0.1:{port}/ws/{_token(room['links']['human'])}") as ws:
            hello = _recv_until(ws, "hello")
            ws.send(json.dumps({"type": "ready"}))
            y = hello["scene"]["table_init"][1]
            fy = 1.0 if y > hello["scene"]["window"][1] / 2 else -1.0
            seq = 0
            deadline = time.monotonic() + 60
            end = None
            while end is None and time.monotonic() < deadline:
                seq += 1
                ws.send(json.dumps({"type": "input", "seq": seq, "force": [0.0, fy]}))
                msg = json.loads(ws.recv(timeout=5))
                if msg["type"] == "end":
                    end = msg
            assert end is not None and end["outcome"] in ("wall", "obstacle", "timeout")
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                saved = httpx.get(f"{base}/admin?format=json", headers=h).json()["episodes"]
                if saved:
                    break
                time.sleep(0.2)
            assert len(saved) == 1 and saved[0]["room"] == room["room"]
            # the next episode: under way when the server is killed
            _recv_until(ws, "next")
            ws.send(json.dumps({"type": "ready"}))
            state = {"step": 0}
            while state["step"] < 15:
                seq += 1
                ws.send(json.dumps({"type": "input", "seq": seq, "force": [0.3, 0.0]}))
                state = _recv_until(ws, "state")
            _kill(proc)
    finally:
        if proc.poll() is None:
            _kill(proc)

    assert (out / saved[0]["path"]).is_file()
    with Store(out / DB_FILE) as store:  # the kill left a readable database, and only
        assert [e.path for e in store.episodes()] == [saved[0]["path"]]  # the finished one
    episode = load_episode(out / saved[0]["path"])
    assert episode.participants[0] == "idle"
    assert not list(out.rglob("*.npz"))[1:], "the episode cut short left a file"

    proc = _start(out, port)
    try:
        assert httpx.get(f"{base}{room['links']['human']}").status_code == 200
        assert httpx.get(f"{base}{link}").status_code == 200
        again = httpx.post(
            f"{base}/api/study/participants", json={"participant": "p07"}, headers=h
        ).json()["link"]
        assert again == link
        data = httpx.get(f"{base}/admin?format=json", headers=h).json()
        assert [e["path"] for e in data["episodes"]] == [saved[0]["path"]]
        r = httpx.get(f"{base}/admin/download/{saved[0]['path']}", headers=h)
        assert r.status_code == 200 and r.content == (out / saved[0]["path"]).read_bytes()
        with connect(f"ws://127.0.0.1:{port}/ws/{_token(link)}") as ws:
            assert _recv_until(ws, "hello")["kind"] == "study"
    finally:
        _kill(proc)


def _recv_until(ws, kind: str) -> dict:
    for _ in range(2000):
        msg = json.loads(ws.recv(timeout=10))
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind}")


# -- the experimenter's page in a real browser ---------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="needs Debian's chromium and chromium-driver (`make test` installs them)",
)
def test_the_experimenter_page_in_a_browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    shots = Path(os.environ.get("COCARRY_SCREENSHOTS") or tmp_path / "screenshots")
    shots.mkdir(parents=True, exist_ok=True)
    out = tmp_path / "out"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    proc = _start(out, port)
    options = Options()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"):
        options.add_argument(arg)
    options.add_argument("--window-size=1100,800")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))

    def arrives(css: str):
        """The element ``css`` once the page a form submitted has come (a loaded machine makes
        the server slow to answer)."""
        return WebDriverWait(driver, 30).until(lambda d: d.find_element(By.CSS_SELECTOR, css))

    try:
        driver.get(f"{base}/admin")
        assert "wrong or missing admin secret" in driver.find_element(By.TAG_NAME, "body").text
        driver.get(f"{base}/admin?secret={SECRET}")
        assert driver.find_element(By.TAG_NAME, "h1").text == "cocarry serve"
        field = driver.find_element(By.NAME, "participant")
        field.send_keys("p03")
        field.submit()
        notice = arrives("p.notice")
        assert notice.text.startswith("Link for participant p03: http://127.0.0.1")
        link = notice.find_element(By.TAG_NAME, "a").get_attribute("href")
        cells = [td.text for td in driver.find_elements(By.CSS_SELECTOR, "table td")]
        assert "p03" in cells and "1 of 60" in cells  # the turing protocol: 60 trials
        # the table cells are styled by admin.css (a real stylesheet, allowed by the CSP)
        td = driver.find_element(By.CSS_SELECTOR, "table td")
        assert td.value_of_css_property("border-top-style") == "solid"
        driver.save_screenshot(str(shots / "admin.png"))
        bad = driver.find_element(By.NAME, "participant")
        bad.send_keys("not/valid")
        driver.execute_script("arguments[0].form.noValidate = true", bad)
        bad.submit()
        assert "Refused:" in arrives("p.notice.refused").text
        driver.save_screenshot(str(shots / "admin_refused.png"))
        errors = [
            e["message"]
            for e in driver.get_log("browser")
            if e["level"] == "SEVERE" and "/admin" not in e["message"].split(" ")[0]
        ]
        assert errors == []
        driver.get(link)  # the participant's link opens the game page
        assert driver.find_element(By.ID, "canvas").is_displayed()
    finally:
        driver.quit()
        _kill(proc)
