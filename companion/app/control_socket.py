"""The daemon's control protocol over a local Unix domain socket.

One request per connection: the client sends one JSON object on one line (UTF-8, at most
``MAX_REQUEST_BYTES`` including the newline, no NaN/Infinity literals) and reads one JSON line
back. Requests are ``{"cmd": NAME, ...}`` with NAME one of ``COMMANDS``; every reply carries
``"ok"``; a refused or failed request has ``"ok": false`` and ``"error"``, one line an operator
can act on. The socket is created owner-only (0600): whoever can open it can fly the vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from pathlib import Path
from typing import Any, Awaitable, Callable, Mapping

from companion.errors import AerograspError
from companion.runtime.flightlog import dumps_json_safe, loads_json_strict

MAX_REQUEST_BYTES = 4096
MAX_REPLY_BYTES = 4 * 1024 * 1024
REQUEST_READ_TIMEOUT_S = 2.0  # a client that connects and says nothing is dropped
COMMANDS = ("status", "start", "abort", "kill", "logs")
SOCKET_NAME = "control.sock"
DEFAULT_RUNTIME_DIR = Path("/run/aerograsp")  # systemd's RuntimeDirectory=aerograsp


class DaemonUnavailable(AerograspError):
    """No daemon answers on the control socket."""

    exit_code = 7


class ProtocolError(AerograspError, ValueError):
    """A request or reply that breaks the protocol."""


def default_socket_path(environ: Mapping[str, str] | None = None) -> Path:
    """``$AEROGRASP_SOCKET``, else ``$RUNTIME_DIRECTORY/control.sock``, else /run/aerograsp/control.sock."""
    env = os.environ if environ is None else environ
    if env.get("AEROGRASP_SOCKET"):
        return Path(env["AEROGRASP_SOCKET"])
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]
    return Path(runtime or DEFAULT_RUNTIME_DIR) / SOCKET_NAME


def encode(message: Mapping[str, Any]) -> bytes:
    return (dumps_json_safe(message, separators=(",", ":")) + "\n").encode("utf-8")


def decode_request(line: bytes) -> dict:
    """The request in ``line``; ProtocolError naming what is wrong otherwise."""
    if len(line) > MAX_REQUEST_BYTES:
        raise ProtocolError(f"request size = {len(line)} bytes: at most {MAX_REQUEST_BYTES}")
    try:
        request = loads_json_strict(line.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ProtocolError(f"request is not one line of JSON ({exc})") from None
    except RecursionError:  # "[[[[…" thousands deep fits in one request line
        raise ProtocolError("request is nested too deeply to be a request") from None
    if not isinstance(request, dict):
        raise ProtocolError(f"request = {type(request).__name__}: must be a JSON object")
    cmd = request.get("cmd")
    if cmd not in COMMANDS:
        raise ProtocolError(f"cmd = {cmd!r}: must be one of {', '.join(COMMANDS)}")
    return request


Handler = Callable[[dict], Awaitable[dict]]


async def serve(path: Path, handler: Handler) -> asyncio.AbstractServer:
    """Listen on ``path`` (0600, parent created 0700); refuses when another daemon answers there."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if path.exists() or path.is_symlink():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise ProtocolError(f"control socket {path}: exists and is not a socket")
        if _answers(path):
            raise ProtocolError(f"control socket {path}: another daemon is already listening")
        path.unlink()  # left behind by a daemon that was killed

    async def on_connection(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            reply = await _answer(reader, handler)
            writer.write(encode(reply))
            await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    old_umask = os.umask(0o177)  # the socket is born 0600: no window where others could connect
    try:
        server = await asyncio.start_unix_server(on_connection, path=str(path), limit=MAX_REQUEST_BYTES)
    finally:
        os.umask(old_umask)
    os.chmod(path, 0o600)
    return server


async def _answer(reader: asyncio.StreamReader, handler: Handler) -> dict:
    try:
        line = await asyncio.wait_for(reader.readuntil(b"\n"), REQUEST_READ_TIMEOUT_S)
    except asyncio.LimitOverrunError:
        return {"ok": False, "error": f"request larger than {MAX_REQUEST_BYTES} bytes: refused"}
    except asyncio.IncompleteReadError as exc:
        if len(exc.partial) >= MAX_REQUEST_BYTES:
            return {"ok": False, "error": f"request larger than {MAX_REQUEST_BYTES} bytes: refused"}
        return {"ok": False, "error": "request not terminated by a newline"}
    except (asyncio.TimeoutError, ValueError):
        return {"ok": False, "error": f"no complete request within {REQUEST_READ_TIMEOUT_S:g} s"}
    try:
        request = decode_request(line)
    except ProtocolError as exc:
        return {"ok": False, "error": str(exc)}
    try:
        reply = await handler(request)
    except AerograspError as exc:
        return {"ok": False, "error": str(exc)}
    except Exception as exc:  # a bug in one command must not take the flight daemon down
        return {"ok": False, "error": f"{request['cmd']} failed: {type(exc).__name__}: {exc}"}
    return reply


def _answers(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True


def request(path: Path, message: Mapping[str, Any], timeout_s: float = 10.0) -> dict:
    """Send one request and return the reply (blocking; for the CLI)."""
    path = Path(path)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise DaemonUnavailable(f"no daemon running (nothing listens on {path}; start `aerograsp serve` "
                                    "or `systemctl start aerograsp`)") from None
        except PermissionError:
            raise DaemonUnavailable(f"control socket {path}: permission denied (it is owner-only; run as the "
                                    "service user, e.g. `sudo -u aerograsp aerograsp ...`)") from None
        s.sendall(encode(message))
        chunks, size = [], 0
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
            if size > MAX_REPLY_BYTES:
                raise ProtocolError(f"reply size > {MAX_REPLY_BYTES} bytes from {path}")
    data = b"".join(chunks)
    if not data:
        raise DaemonUnavailable(f"the daemon on {path} closed the connection without a reply")
    reply = loads_json_strict(data.decode("utf-8"))
    if not isinstance(reply, dict) or "ok" not in reply:
        raise ProtocolError(f"reply from {path} is not a protocol reply: {json.dumps(reply)[:200]}")
    return reply
