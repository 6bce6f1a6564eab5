"""Bus URLs -> python-can buses (CAN FD throughout), and a loopback python-can-remote server.

=====================================  ===================================================
``virtual://NAME``                     python-can ``virtual`` bus, in-process (default)
``remote://HOST:PORT``                 python-can-remote client (``ws://HOST:PORT/``), for
                                       nodes in other processes; any host for the client
``socketcan://IFNAME``                 Linux SocketCAN (``vcan0``, ``can0``)
``shm://NAME``                         shared-memory rings between the processes of this
                                       machine (`bus.shm`; hosted by `bus.shm.ShmHost`)
=====================================  ===================================================

``open_bus(url)`` raises :class:`BusURLError` (a ``ValueError``, one-line message) for
a malformed URL and :class:`BusUnavailableError` (a subclass) when the interface
cannot be opened (no server listening, no AF_CAN in the kernel, no such interface).

:func:`start_remote_server` runs a python-can-remote server on 127.0.0.1 (never any
other address) in a thread or a child process, serving one ``virtual`` channel: every
``remote://`` client on that port and, for the thread variant, every in-process
``virtual://CHANNEL`` bus share the frames. The server has no authentication, which
is why it only ever binds loopback.
"""
from __future__ import annotations

import ipaddress
import re
import socket
import subprocess
import sys
import threading
import time
from typing import NamedTuple

from wmr_cosim.errors import UserError

_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")
_IFNAME = re.compile(r"[A-Za-z0-9_.\-]{1,15}\Z")  # Linux IFNAMSIZ - 1
_HOST = re.compile(r"[A-Za-z0-9.\-]{1,253}\Z")
SCHEMES = ("virtual", "remote", "socketcan", "shm")
_USAGE = "expected virtual://NAME, remote://HOST:PORT, socketcan://IFNAME or shm://NAME"


class BusURLError(UserError, ValueError):
    """A bus URL that cannot be used (one-line message)."""


class BusUnavailableError(BusURLError):
    """A well-formed bus URL whose interface cannot be opened here."""


class BusURL(NamedTuple):
    scheme: str
    channel: str  # NAME, IFNAME, or the ws:// URL for remote
    host: str | None = None
    port: int | None = None


def parse_bus_url(url: str) -> BusURL:
    """Check a bus URL without opening anything."""
    if not isinstance(url, str):
        raise BusURLError(f"bus URL must be a string, got {type(url).__name__}")
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise BusURLError(f"malformed bus URL {url!r}: {_USAGE}")
    if scheme not in SCHEMES:
        raise BusURLError(f"unknown bus URL scheme {scheme!r} in {url!r}: {_USAGE}")
    if scheme == "virtual":
        if not _NAME.match(rest):
            raise BusURLError(f"malformed bus URL {url!r}: NAME must be 1-64 of A-Z a-z 0-9 _ . -")
        return BusURL("virtual", rest)
    if scheme == "shm":
        if not _NAME.match(rest):
            raise BusURLError(f"malformed bus URL {url!r}: NAME must be 1-64 of A-Z a-z 0-9 _ . -")
        return BusURL("shm", rest)
    if scheme == "socketcan":
        if not _IFNAME.match(rest):
            raise BusURLError(f"malformed bus URL {url!r}: IFNAME must be 1-15 of A-Z a-z 0-9 _ . -")
        return BusURL("socketcan", rest)
    # remote://HOST:PORT  (IPv6 as [::1]:PORT); an optional trailing '/' is allowed
    hostport = rest[:-1] if rest.endswith("/") else rest
    m = re.fullmatch(r"\[([0-9A-Fa-f:.]+)\]:(\d{1,5})|([^:/\[\]]+):(\d{1,5})", hostport)
    if not m:
        raise BusURLError(f"malformed bus URL {url!r}: expected remote://HOST:PORT")
    host = m.group(1) or m.group(3)
    port = int(m.group(2) or m.group(4))
    if m.group(1):
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise BusURLError(f"malformed bus URL {url!r}: bad IPv6 address") from None
    elif not _HOST.match(host):
        raise BusURLError(f"malformed bus URL {url!r}: bad host {host!r}")
    if not 1 <= port <= 65535:
        raise BusURLError(f"malformed bus URL {url!r}: port must be 1..65535")
    ws_host = f"[{host}]" if m.group(1) else host
    return BusURL("remote", f"ws://{ws_host}:{port}/", host, port)


SOCKETCAN_RCVBUF = 8 << 20  # bytes: ~100 000 CAN FD frames of 72 bytes (+ kernel overhead)


def _large_receive_buffer(bus) -> None:
    """The kernel drops frames a raw CAN socket cannot buffer (the default ~200 kB holds a
    few thousand): a process held up for a moment (a loaded host, an emulated CPU) would lose
    weight segments and count fewer frames than were on the wire. Ask for SOCKETCAN_RCVBUF
    (SO_RCVBUFFORCE where permitted, else SO_RCVBUF up to the system's rmem_max)."""
    sock = getattr(bus, "socket", None)
    if sock is None:
        return
    force = getattr(socket, "SO_RCVBUFFORCE", 33 if sys.platform.startswith("linux") else None)  # not in Python's socket
    for opt in (force, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, SOCKETCAN_RCVBUF)
            return
        except OSError:
            continue


def socketcan_available() -> tuple[bool, str]:
    """(True, "") if this kernel can create a CAN_RAW socket, else (False, reason)."""
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return False, "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"the kernel has no AF_CAN support ({exc.strerror or exc})"
    s.close()
    return True, ""


def open_bus(url: str = "virtual://wmr", *, receive_own_messages: bool = False, timeout: float = 5.0,
             can_filters: list[dict] | None = None):
    """A python-can bus for a bus URL, CAN FD enabled.

    ``can_filters`` (python-can's ``[{"can_id", "can_mask", "extended"}]``) is an acceptance
    filter applied where the interface can: in the kernel for SocketCAN, in the relay for
    python-can-remote (the client hands its config to the server's bus, so rejected frames
    never cross the socket), in software for the virtual bus.
    """
    import can

    u = parse_bus_url(url)
    if u.scheme == "virtual":
        from .virtual import FastVirtualBus  # python-can's virtual bus, cheaper per-receiver copy

        return FastVirtualBus(channel=u.channel, fd=True, receive_own_messages=receive_own_messages,
                              can_filters=can_filters)
    if u.scheme == "shm":
        from .shm import ShmBus, shm_available

        ok, why = shm_available()
        if not ok:
            raise BusUnavailableError(f"{url}: {why}")
        try:
            return ShmBus(u.channel, receive_own_messages=receive_own_messages, can_filters=can_filters)
        except can.CanError as exc:
            raise BusUnavailableError(f"{url}: {_one_line(exc)}") from None
    if u.scheme == "socketcan":
        ok, why = socketcan_available()
        if not ok:
            raise BusUnavailableError(f"{url}: SocketCAN is unavailable on this machine: {why}")
        try:
            bus = can.Bus(interface="socketcan", channel=u.channel, fd=True,
                          receive_own_messages=receive_own_messages, can_filters=can_filters)
        except (OSError, can.CanError) as exc:
            raise BusUnavailableError(f"{url}: cannot open SocketCAN interface {u.channel!r}: {_one_line(exc)}") from None
        _large_receive_buffer(bus)
        return bus
    # remote: probe the TCP port first for a clear message (python-can-remote's own errors are noisy)
    try:
        with socket.create_connection((u.host, u.port), timeout=timeout):
            pass
    except OSError as exc:
        raise BusUnavailableError(
            f"{url}: cannot connect to a python-can-remote server at {u.host}:{u.port} ({_one_line(exc)})"
        ) from None
    extra = {"can_filters": can_filters} if can_filters else {}
    # python-can-remote's client waits for the server's HTTP upgrade answer without a timeout: a
    # port that accepts and never answers (not a relay, a hung one) would hold this process for
    # ever. The handshake runs in a helper thread, given `timeout` (the answer to its bus request
    # has 5 s of its own); past that the helper is left blocked (a daemon) and this is one line.
    box: dict = {}

    def connect() -> None:
        try:
            box["bus"] = can.Bus(interface="remote", channel=u.channel, fd=True, **extra)
        except Exception as exc:  # noqa: BLE001 - the remote client raises assorted types
            box["error"] = exc

    th = threading.Thread(target=connect, name=f"remote-handshake:{u.port}", daemon=True)
    th.start()
    th.join(timeout + 5.0)
    if th.is_alive():
        raise BusUnavailableError(f"{url}: python-can-remote handshake failed: no answer from {u.host}:{u.port} "
                                  f"within {timeout + 5.0:g} s (is it a python-can-remote server?)")
    if "error" in box:
        raise BusUnavailableError(f"{url}: python-can-remote handshake failed: {_one_line(box['error'])}")
    return box["bus"]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class RemoteServerHandle:
    """A running loopback python-can-remote server: ``.url``, ``.port``, ``.stop()``."""

    def __init__(self, host: str, port: int, channel: str, stop_fn) -> None:
        self.host, self.port, self.channel = host, port, channel
        self._stop = stop_fn

    @property
    def url(self) -> str:
        return f"remote://{self.host}:{self.port}"

    def stop(self) -> None:
        if self._stop is not None:
            stop, self._stop = self._stop, None
            stop()

    def __enter__(self) -> "RemoteServerHandle":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def start_remote_server(port: int = 0, channel: str = "wmr", *, host: str = "127.0.0.1",
                        mode: str = "thread", timeout: float = 10.0) -> RemoteServerHandle:
    """Start python-can-remote on a loopback address, serving virtual channel ``channel``.

    ``port=0`` picks a free port. ``mode`` is "thread" (in this process; in-process
    ``virtual://CHANNEL`` buses see the remote clients' frames) or "process" (a child
    ``python -m can_remote``, stopped by ``.stop()``).
    """
    try:
        if not ipaddress.ip_address(host).is_loopback:
            raise ValueError
    except ValueError:
        raise BusURLError(f"refusing to start a bus server on {host!r}: only loopback addresses (127.0.0.1)") from None
    if not _NAME.match(channel):
        raise BusURLError(f"bad virtual channel name {channel!r}")
    if mode == "thread":
        import logging

        from can_remote.server import RemoteServer

        logging.getLogger("can_remote").setLevel(logging.WARNING)
        server = RemoteServer(host, int(port), interface="virtual", channel=channel, fd=True)
        # a client whose connection breaks (a controller process killed mid-run) ends its handler thread;
        # socketserver would print that thread's traceback into the run's stderr: the run reports the
        # death itself (an ERROR event, one line)
        server.handle_error = lambda request, client_address: None
        th = threading.Thread(target=server.serve_forever, name=f"can-remote:{server.server_port}", daemon=True)
        th.start()

        def stop() -> None:
            server.shutdown()
            server.server_close()
            for client in list(server.clients):
                client.running = False
            th.join(timeout)

        return RemoteServerHandle(host, server.server_port, channel, stop)
    if mode != "process":
        raise ValueError(f"mode must be 'thread' or 'process', not {mode!r}")
    port = int(port) or _free_port(host)
    proc = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", channel, "--fd", "-H", host, "-p", str(port)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                proc.wait()
                raise BusUnavailableError(f"python-can-remote server did not start on {host}:{port}") from None
            time.sleep(0.05)

    def stop_proc() -> None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    return RemoteServerHandle(host, port, channel, stop_proc)
