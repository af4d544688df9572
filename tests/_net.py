"""Network helpers shared by the tests that start servers on fixed ports."""

import socket

import pytest


def free_ports(n: int = 1) -> int:
    """A port p with p .. p+n-1 free at the moment of asking (for commands that take fixed ports)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = s.getsockname()[1]
        if p + n >= 65535:
            continue
        socks = []
        try:
            for k in range(n):
                t = socket.socket()
                socks.append(t)
                t.bind(("127.0.0.1", p + k))
            return p
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    pytest.skip("no free port range")
