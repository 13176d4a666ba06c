"""Just enough RFC 6455 for RWS subscriptions: the server handshake, text frames out, close in."""

from __future__ import annotations

import base64
import hashlib
import select
import socket
import struct

_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def accept_key(client_key: str) -> str:
    """Sec-WebSocket-Accept for a client's Sec-WebSocket-Key."""
    return base64.b64encode(hashlib.sha1((client_key + _GUID).encode()).digest()).decode()


def text_frame(text: str) -> bytes:
    """One unmasked server-to-client text frame."""
    payload = text.encode("utf-8")
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x81, n)
    elif n < 65536:
        head = struct.pack("!BBH", 0x81, 126, n)
    else:
        head = struct.pack("!BBQ", 0x81, 127, n)
    return head + payload


def close_frame() -> bytes:
    """A close frame with status 1000."""
    return struct.pack("!BBH", 0x88, 2, 1000)


def peer_closed(sock: socket.socket) -> bool:
    """True when the client sent a close frame or dropped the connection (non-blocking check)."""
    readable, _, _ = select.select([sock], [], [], 0)
    if not readable:
        return False
    try:
        data = sock.recv(4096)
    except OSError:
        return True
    # Any close opcode (0x8) or EOF ends the subscription; pings and other frames are ignored.
    return not data or (data[0] & 0x0F) == 0x8
