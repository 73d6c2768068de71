"""Newline-delimited text over a socket, read in a loop that a stop event ends (every wait bounded)."""

from __future__ import annotations

import socket
import threading
from typing import Iterator

MAX_LINE = 65536  # bytes; a longer line ends the connection (the dashboard's and URScript's lines are short)


class LineTooLong(ValueError):
    pass


def read_lines(conn: socket.socket, stop: threading.Event, bufsize: int = 4096, timeout_s: float = 0.2,
               max_line: int = MAX_LINE) -> Iterator[str]:
    """Lines (without the newline, undecodable bytes replaced) until the peer closes, an error, or ``stop``.
    Each received chunk is scanned once; LineTooLong when ``max_line`` bytes arrive without a newline."""
    conn.settimeout(timeout_s)
    buf = bytearray()
    while not stop.is_set():
        try:
            data = conn.recv(bufsize)
        except socket.timeout:
            continue
        except OSError:
            return
        if not data:
            return
        scan = len(buf)  # everything before has no newline
        buf += data
        start = 0
        while (end := buf.find(b"\n", scan)) >= 0:
            yield buf[start:end].decode("utf-8", "replace")
            start = scan = end + 1
        del buf[:start]
        if len(buf) > max_line:
            raise LineTooLong(f"{len(buf)} bytes without a newline (at most {max_line}): connection closed")
