"""Signalling and reaping the processes a cluster or a tracking server started
(``psutil.Process`` objects), and probing a port."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterable


def signal_all(procs: Iterable, signum: int) -> None:
    """Send ``signum`` to each of ``procs``; one already gone (or not ours) is skipped."""
    for proc in procs:
        try:
            proc.send_signal(signum)
        except Exception:  # psutil.NoSuchProcess, psutil.AccessDenied
            pass


def wait_gone(procs: Iterable, timeout_s: float) -> list:
    """Wait up to ``timeout_s`` until ``procs`` exited or became zombies (their parent
    may not reap them); return those still alive."""
    import psutil

    deadline = time.monotonic() + timeout_s
    alive = list(procs)
    while alive:
        still = []
        for proc in alive:
            try:
                if proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE:
                    still.append(proc)
            except psutil.Error:
                pass
        alive = still
        if not alive or time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    return alive


def address_family(host: str) -> int:
    """``AF_INET6`` for an IPv6 address, else ``AF_INET``."""
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def port_free(host: str, port: int) -> bool:
    """Can ``port`` be bound on ``host`` (IPv4 or IPv6) now?"""
    with socket.socket(address_family(host), socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True
