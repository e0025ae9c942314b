"""A CAN bus between processes of one host: a small server speaking the socketcand protocol on loopback.

python-can's ``virtual`` interface connects buses of one process only, and SocketCAN's ``vcan`` needs a
kernel module and root. The hub lets nodes in separate processes (bridge, vehicle_sim, the CAN recorder)
share a simulated bus through python-can's own ``socketcand`` client::

    hub = CanHub()                     # 127.0.0.1, a free port
    os.environ["CAN_CONFIG"] = json.dumps(hub.client_config())  # host/port for can.Bus(interface="socketcand")
    can.Bus(interface="socketcand", channel="vcan_idc")

Every frame a client sends goes to every other client that opened the same channel, in the order the hub
received them (one thread, so the order is the same for all), stamped with the hub's wall clock; a sender
never gets its own frames back (as ``receive_own_messages=False``). Only data frames are carried. A client
that joins receives frames from :data:`JOIN_DELAY_S` after its handshake on (python-can's client reads the
handshake's last ``< ok >`` with one ``recv``: a frame right behind it would be read as part of it).

``python -m idc_bridge.can_hub [--port N]`` runs one in the foreground (the closed loop and ``idc_sim.launch.py``
start it so); :func:`hub_clients` asks it how many clients a channel has.
"""

from __future__ import annotations

import argparse
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 29536
JOIN_DELAY_S = 0.1  # a new client gets frames this long after its handshake [s]
SERVING = "can_hub: serving socketcand on"  # the first line ``main`` prints, with host:port
MAX_PENDING = 4096  # a client's unparsed input longer than this is garbage: dropped [characters]


@dataclass
class _Client:
    sock: socket.socket
    name: str
    state: str = "open"  # open -> rawmode -> active
    channel: str = ""
    active_from: float = float("inf")
    buffer: str = ""
    sent: int = 0
    received: int = 0


def parse_send(text: str) -> tuple[str, bytes]:
    """``< send ID LEN B0 B1 ... >`` (hex, socketcand) -> (ID as sent, data).

    Raises:
        ValueError: not a send command, or the length does not match the data.
    """
    parts = text.strip("<> ").split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a socketcand send command: {text!r}")
    can_id, length = parts[1], int(parts[2], 16)
    int(can_id, 16)  # raises on a bad identifier
    data = bytes(int(b, 16) for b in parts[3:])
    if len(data) != length or len(can_id) not in (3, 8):
        raise ValueError(f"socketcand send with length {length}, {len(data)} data bytes, id {can_id!r}: {text!r}")
    return can_id, data


def frame_text(can_id: str, data: bytes, timestamp: float) -> str:
    """The socketcand ``< frame ID SECONDS DATA >`` line python-can's client parses (data as one hex run)."""
    return f"< frame {can_id} {timestamp:.6f} {data.hex().upper()} >"


@dataclass
class HubStats:
    """Counts since start: frames carried, deliveries to clients, commands refused, clients seen."""

    frames: int = 0
    deliveries: int = 0
    refused: int = 0
    clients: int = 0
    last_refusal: str = ""
    by_channel: dict = field(default_factory=dict)


class CanHub:
    """The hub (see the module doc): serves from construction until :meth:`close`, on its own thread."""

    def __init__(self, host: str = LOOPBACK, port: int = 0) -> None:
        if host not in (LOOPBACK, "localhost", "::1"):
            raise ValueError(f"CanHub host {host!r}: the simulated bus stays on this host (loopback only)")
        self.host = host
        self._server = socket.create_server((host, port))
        self.port = int(self._server.getsockname()[1])
        self._clients: dict[socket.socket, _Client] = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.stats = HubStats()
        self._thread = threading.Thread(target=self._serve, daemon=True, name="can-hub")
        self._thread.start()

    def client_config(self) -> dict:
        """What ``can.Bus(interface="socketcand", ...)`` needs besides the channel (python-can reads it from the
        ``CAN_CONFIG`` environment variable as JSON)."""
        return {"host": self.host, "port": self.port, "tcp_tune": True}

    def active_clients(self, channel: str | None = None) -> int:
        """Clients past the handshake (on ``channel``, or on any)."""
        now = time.monotonic()
        with self._lock:
            return sum(
                1
                for c in self._clients.values()
                if c.state == "active" and c.active_from <= now and (channel is None or c.channel == channel)
            )

    # ----------------------------------------------------------------------------------------- the loop

    def _serve(self) -> None:
        self._server.setblocking(False)
        while not self._stop.is_set():
            socks = [self._server, *self._clients]
            try:
                ready, _, _ = select.select(socks, [], [], 0.1)
            except (OSError, ValueError):
                self._drop_closed()
                continue
            for s in ready:
                if s is self._server:
                    self._accept()
                else:
                    self._read(s)

    def _accept(self) -> None:
        try:
            sock, addr = self._server.accept()
        except OSError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(1.0)  # a client that stops reading is dropped, not waited for forever
        with self._lock:
            self._clients[sock] = _Client(sock, f"{addr[0]}:{addr[1]}")
            self.stats.clients += 1
        self._send(self._clients[sock], "< hi >")

    def _read(self, sock: socket.socket) -> None:
        c = self._clients.get(sock)
        if c is None:
            return
        try:
            chunk = sock.recv(65536)
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(c)
            return
        c.buffer += chunk.decode("ascii", errors="replace")
        while True:
            start, end = c.buffer.find("<"), c.buffer.find(">")
            if end < 0:
                if len(c.buffer) > MAX_PENDING:
                    self._refuse(c, f"{len(c.buffer)} characters without '>'")
                    c.buffer = ""
                return
            command, c.buffer = c.buffer[start if 0 <= start < end else 0 : end + 1], c.buffer[end + 1 :]
            self._command(c, command)

    def _command(self, c: _Client, text: str) -> None:
        words = text.strip("<> ").split()
        if c.state == "open":
            if len(words) == 2 and words[0] == "clients":  # a query, not socketcand: how many are on a channel
                self._send(c, f"< clients {self.active_clients(words[1])} >")
                self._drop(c)
            elif len(words) == 2 and words[0] == "open":
                c.channel, c.state = words[1], "rawmode"
                self._send(c, "< ok >")
            else:
                self._refuse(c, f"expected '< open CHANNEL >', got {text!r}")
                self._send(c, "< error >")
            return
        if c.state == "rawmode":
            if words == ["rawmode"]:
                c.state, c.active_from = "active", time.monotonic() + JOIN_DELAY_S
                self._send(c, "< ok >")
            else:
                self._refuse(c, f"expected '< rawmode >', got {text!r}")
                self._send(c, "< error >")
            return
        try:
            can_id, data = parse_send(text)
        except ValueError as exc:
            self._refuse(c, str(exc))
            return
        c.received += 1
        line = frame_text(can_id, data, time.time())
        now = time.monotonic()
        with self._lock:
            self.stats.frames += 1
            self.stats.by_channel[c.channel] = self.stats.by_channel.get(c.channel, 0) + 1
            targets = [
                o
                for o in self._clients.values()
                if o is not c and o.state == "active" and o.channel == c.channel and o.active_from <= now
            ]
        for o in targets:
            if self._send(o, line):
                o.sent += 1
                self.stats.deliveries += 1

    def _send(self, c: _Client, text: str) -> bool:
        try:
            c.sock.sendall(text.encode("ascii"))
            return True
        except OSError:
            self._drop(c)
            return False

    def _refuse(self, c: _Client, what: str) -> None:
        self.stats.refused += 1
        self.stats.last_refusal = f"{c.name}: {what}"

    def _drop(self, c: _Client) -> None:
        with self._lock:
            self._clients.pop(c.sock, None)
        try:
            c.sock.close()
        except OSError:
            pass

    def _drop_closed(self) -> None:
        for c in list(self._clients.values()):
            if c.sock.fileno() < 0:
                self._drop(c)

    def close(self) -> None:
        """Stop serving and close every connection."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for c in list(self._clients.values()):
            self._drop(c)
        self._server.close()

    def __enter__(self) -> "CanHub":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def hub_clients(host: str, port: int, channel: str, timeout_s: float = 2.0) -> int:
    """How many clients a hub (in another process) has on ``channel`` past their handshake.

    Raises:
        OSError: no hub answers there.
    """
    with socket.create_connection((host, port), timeout=timeout_s) as s:
        if s.recv(64) != b"< hi >":
            raise OSError(f"{host}:{port} is no CanHub")
        s.sendall(f"< clients {channel} >".encode("ascii"))
        words = s.recv(64).decode("ascii", errors="replace").strip("<> ").split()
    if len(words) != 2 or words[0] != "clients":
        raise OSError(f"{host}:{port}: unexpected answer {words}")
    return int(words[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m idc_bridge.can_hub", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help="TCP port on 127.0.0.1, 0 = any free one (default: %(default)s)"
    )
    args = ap.parse_args(argv)
    try:
        hub = CanHub(port=args.port)
    except OSError as exc:
        print(f"can_hub: cannot listen on {LOOPBACK}:{args.port}: {exc}", file=sys.stderr)
        return 1
    print(f'{SERVING} {LOOPBACK}:{hub.port} (CAN_CONFIG=\'{{"host": "{LOOPBACK}", "port": {hub.port}}}\')', flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        hub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
