"""The simulated stage (capture/simulator.py) served to a client: on a pty (``PtyServer``: what
``focalsweep stage simulate`` and ``--stage sim`` open) or on 127.0.0.1 (``TcpServer``: a
``socket://`` URL), one command line in, its replies out (``serve_lines``)."""

from __future__ import annotations

import os
import threading
import time
import tty
from typing import Any

from .simulator import ZaberSimulator


def serve_lines(sim: ZaberSimulator, selectable, recv, send, stop: threading.Event, on_unplug) -> None:
    """The serving loop shared by the pty and TCP servers: command lines in, replies out."""
    import select

    buf = b""
    while not stop.is_set():
        try:
            sim.tick()
            if sim.frozen():  # a stopped controller: nothing is read or answered, commands queue up
                time.sleep(0.005)
                continue
            r, _, _ = select.select([selectable], [], [], 0.005)
            sim.tick()
            if sim.unplug_requested:
                on_unplug()
                return
            if not r:
                continue
            chunk = recv()
        except (OSError, ValueError):
            return
        if not chunk:
            return
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            out = sim.handle(line + b"\n")
            if sim.faults.delay_s:
                time.sleep(sim.faults.delay_s)
            for o in out:
                try:
                    send(o)
                except OSError:
                    return


class PtyServer:
    """Serves a simulator on a pty; ``path`` is what a client opens."""

    def __init__(self, sim: ZaberSimulator):
        if sim.faults.refuse_start:
            raise RuntimeError("simulator refused to start (fault knob refuse_start)")
        self.sim = sim
        self.master, self.slave = os.openpty()
        self._fd_lock = threading.Lock()
        tty.setraw(self.slave)  # else early writes echo back as commands
        self.path = os.ttyname(self.slave)
        self._stop = threading.Event()
        m = self.master
        self._thread = threading.Thread(target=serve_lines, daemon=True, args=(
            sim, m, lambda: os.read(m, 4096), lambda b: os.write(m, b), self._stop, self._close_fds))
        self._thread.start()

    def unplug(self):
        """Close the pty under the client's feet."""
        self._stop.set()
        # wait for the serving thread first: once closed, the fd numbers may be reused by the next
        # pty, and a thread still selecting on them would answer for the wrong device
        if threading.current_thread() is not self._thread:
            self._thread.join(2.0)
        self._close_fds()

    def _close_fds(self):
        with self._fd_lock:
            fds, self.master, self.slave = (self.master, self.slave), -1, -1
        for fd in fds:
            if fd < 0:
                continue  # already closed (its number may belong to another file by now)
            try:
                os.close(fd)
            except OSError:
                pass

    close = unplug


class TcpServer:
    """Serves a simulator on 127.0.0.1 (``url`` = socket://127.0.0.1:PORT), one client at a time."""

    def __init__(self, sim: ZaberSimulator):
        import socket

        if sim.faults.refuse_start:
            raise RuntimeError("simulator refused to start (fault knob refuse_start)")
        self.sim = sim
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.sock.settimeout(0.05)
        self.url = f"socket://127.0.0.1:{self.sock.getsockname()[1]}"
        self._stop = threading.Event()
        self._conn: Any = None  # the connected socket
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self):

        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conn = conn
            serve_lines(self.sim, conn, lambda conn=conn: conn.recv(4096), conn.sendall, self._stop, self._drop)
            self._drop()

    def _drop(self):
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self._drop()
        self.sock.close()

    unplug = close
