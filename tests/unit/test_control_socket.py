import asyncio
import json
import socket
import stat

import pytest

from companion.app.control_socket import (
    MAX_REQUEST_BYTES,
    DaemonUnavailable,
    ProtocolError,
    decode_request,
    default_socket_path,
    encode,
    request,
    serve,
)


def test_decode_accepts_a_command_and_rejects_everything_else():
    assert decode_request(b'{"cmd": "start", "mission": "hover"}\n') == {"cmd": "start", "mission": "hover"}
    for bad in (b"not json\n", b"[1, 2]\n", b'{"cmd": "selfdestruct"}\n', b'{"cmd": "status", "x": NaN}\n',
                b"\xff\xfe\n", b'{"cmd": "start", "mission": "' + b"a" * MAX_REQUEST_BYTES + b'"}\n',
                b"[" * 2000 + b"]" * 2000 + b"\n", b'{"cmd": ' + b"[" * 2000 + b"]" * 2000 + b"}\n"):
        with pytest.raises(ProtocolError):
            decode_request(bad)


def test_encode_is_one_json_line():
    line = encode({"ok": True, "rate": float("nan")})
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == {"ok": True, "rate": None}


def test_default_socket_path_precedence():
    assert str(default_socket_path({"AEROGRASP_SOCKET": "/x/s", "RUNTIME_DIRECTORY": "/r"})) == "/x/s"
    assert str(default_socket_path({"RUNTIME_DIRECTORY": "/r"})) == "/r/control.sock"
    assert str(default_socket_path({})) == "/run/aerograsp/control.sock"


def _raw(path, payload: bytes) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(path))
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        return json.loads(s.makefile("rb").readline())


def test_server_is_owner_only_rejects_bad_requests_and_keeps_answering(tmp_path):
    path = tmp_path / "run" / "control.sock"
    seen = []

    async def handler(req):
        seen.append(req)
        if req["cmd"] == "abort":
            raise RuntimeError("boom")
        return {"ok": True, "echo": req["cmd"]}

    async def scenario():
        server = await serve(path, handler)
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        call = lambda payload: asyncio.to_thread(_raw, path, payload)  # noqa: E731
        oversize = await call(b'{"cmd":"status","pad":"' + b"x" * (2 * MAX_REQUEST_BYTES) + b'"}\n')
        malformed = await call(b"{nope\n")
        unterminated = await call(b'{"cmd":"status"}')
        failing = await call(b'{"cmd":"abort"}\n')
        good = await asyncio.to_thread(request, path, {"cmd": "status"})
        server.close()
        await server.wait_closed()
        return oversize, malformed, unterminated, failing, good

    oversize, malformed, unterminated, failing, good = asyncio.run(scenario())
    assert not oversize["ok"] and "larger than" in oversize["error"]
    assert not malformed["ok"] and "JSON" in malformed["error"]
    assert not unterminated["ok"] and "newline" in unterminated["error"]
    assert not failing["ok"] and "RuntimeError: boom" in failing["error"]
    assert good == {"ok": True, "echo": "status"}
    assert [r["cmd"] for r in seen] == ["abort", "status"]  # the bad requests never reached the handler


def test_stale_socket_is_replaced_but_a_live_one_is_refused(tmp_path):
    path = tmp_path / "control.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # a killed daemon leaves the file behind

    async def handler(req):
        return {"ok": True}

    async def scenario():
        server = await serve(path, handler)
        with pytest.raises(ProtocolError, match="already listening"):
            await serve(path, handler)
        server.close()
        await server.wait_closed()

    asyncio.run(scenario())


def test_client_without_daemon_says_so(tmp_path):
    with pytest.raises(DaemonUnavailable, match="no daemon running"):
        request(tmp_path / "absent.sock", {"cmd": "status"})
