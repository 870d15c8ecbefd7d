"""The listening socket: binds, accepts in a background thread and serves each connection in
a thread of its own, at most ``max_connections`` at once (beyond: a fatal ``server_busy``
error). Other clients are never affected by one connection's problems.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from diffpour.real_world.serving import wire
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.connection import POLL_S, Connection, drain
from diffpour.real_world.serving.handlers import RequestHandler

log = logging.getLogger(__name__)


class Listener:
    """Accepts connections on ``config.host``:``config.port`` for ``handler``."""

    def __init__(self, config: ServerConfig, handler: RequestHandler):
        self.config = config
        self.handler = handler
        self.stop = threading.Event()
        self.address: tuple[str, int] | None = None
        self._socket: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._connections: dict[int, tuple[socket.socket, threading.Thread]] = {}
        self._connections_lock = threading.Lock()
        self._next_connection = 0

    @property
    def open_connections(self) -> int:
        with self._connections_lock:
            return len(self._connections)

    @property
    def started(self) -> bool:
        return self._socket is not None

    @property
    def accepting(self) -> bool:
        """Whether the accept thread runs."""
        return self._accept_thread is not None and self._accept_thread.is_alive()

    def start(self) -> tuple[str, int]:
        """Bind, listen and accept in a background thread; return the bound address."""
        if self._socket is not None:
            raise RuntimeError("the server is already started")
        listener = socket.create_server((self.config.host, self.config.port), reuse_port=False)
        listener.settimeout(POLL_S)
        self._socket = listener
        self.address = listener.getsockname()[:2]
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="policy-server-accept", daemon=True
        )
        self._accept_thread.start()
        return self.address

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop accepting, let requests in progress finish and close every connection."""
        self.stop.set()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout_s)
        if self._socket is not None:
            self._socket.close()
        with self._connections_lock:
            threads = [t for _, t in self._connections.values()]
        deadline = time.monotonic() + timeout_s
        for thread in threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        with self._connections_lock:
            for conn, _ in self._connections.values():
                conn.close()
            self._connections.clear()

    def _accept_loop(self) -> None:
        while not self.stop.is_set():
            try:
                conn, peer = self._socket.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._connections_lock:
                if len(self._connections) >= self.config.max_connections:
                    _refuse(
                        conn,
                        "server_busy",
                        f"already {self.config.max_connections} connections (max_connections)",
                    )
                    continue
                conn_id = self._next_connection
                self._next_connection += 1
                thread = threading.Thread(
                    target=self._serve,
                    args=(conn, conn_id, peer),
                    name=f"policy-server-conn-{conn_id}",
                    daemon=True,
                )
                self._connections[conn_id] = (conn, thread)
            thread.start()

    def _serve(self, conn: socket.socket, conn_id: int, peer) -> None:
        log.info("connection %d from %s:%d", conn_id, *peer[:2])
        try:
            Connection(conn, conn_id, self.config, self.handler, self.stop).serve()
        finally:
            with self._connections_lock:
                self._connections.pop(conn_id, None)
            conn.close()
            log.info("connection %d closed", conn_id)


def _refuse(conn: socket.socket, code: str, message: str) -> None:
    try:
        conn.settimeout(1.0)
        wire.send_message(conn, "error", {"code": code, "message": message, "fatal": True})
    except OSError:
        pass
    drain(conn, 1 << 20, timeout_s=0.2)
    conn.close()
