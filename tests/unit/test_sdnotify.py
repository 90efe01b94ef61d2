import os
import socket

from companion.app.sdnotify import Notifier


def _listener(tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    sock.bind(str(path))
    sock.settimeout(2.0)
    return sock, str(path)


def test_ready_status_and_stopping_datagrams(tmp_path):
    sock, path = _listener(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.ready("devices up\nall four")
    assert sock.recv(4096) == b"READY=1\nSTATUS=devices up all four"
    assert n.status("flying hover")
    assert sock.recv(4096) == b"STATUS=flying hover"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()
    sock.close()


def test_watchdog_only_when_systemd_watches_this_process(tmp_path):
    sock, path = _listener(tmp_path)
    watched = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert watched.watchdog_period_s == 2.0
    assert watched.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    other_pid = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other_pid.watchdog_period_s is None and not other_pid.watchdog()
    unset = Notifier({"NOTIFY_SOCKET": path})
    assert not unset.watchdog()
    sock.setblocking(False)
    try:
        sock.recv(4096)
        raise AssertionError("a kick was sent without a watchdog")
    except BlockingIOError:
        pass
    sock.close()


def test_abstract_namespace_address():
    name = f"aerograsp-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
    assert sock.recv(4096) == b"READY=1"
    sock.close()


def test_without_notify_socket_nothing_is_sent_and_nothing_fails():
    n = Notifier({})
    assert not n.enabled
    assert not n.ready("x") and not n.watchdog() and not n.stopping()


def test_vanished_listener_does_not_raise(tmp_path):
    sock, path = _listener(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path})
    sock.close()
    os.unlink(path)
    assert not n.ready()
