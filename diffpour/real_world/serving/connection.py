"""One client connection: its deadlines, the shared-secret handshake, then frames in and
replies out (the requests go to :class:`~.handlers.RequestHandler`).

Deadlines, so that no peer holds one of the ``max_connections`` slots by saying nothing or
trickling bytes: a connection's first whole frame must be in within ``handshake_timeout_s``
(5 s) of connecting (``handshake_timeout``); with a secret it must also have authenticated (the
``auth`` frame, then a frame with a valid tag) within ``auth_timeout_s`` (``auth_timeout``);
a frame, once its first byte is in, must be complete within ``frame_timeout_s``
(``frame_timeout``; before a handshake deadline, that one); a connection that sends no frame
for ``idle_timeout_s`` (60 s; None: never) is closed (``idle_timeout``); the session stays,
and :class:`~.policy_client.PolicyClient` reconnects and resumes it on its next call.

A fatal problem (bad frame prefix, oversized or truncated frame, failed authentication, a
session taken over by another connection, a missed deadline, the server shutting down) gets
an ``error`` reply and closes the connection; any other gets an ``error`` reply only.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from dataclasses import dataclass

from diffpour.real_world.serving import frame_auth, wire
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.handlers import RequestHandler
from diffpour.real_world.serving.validation import RequestError

log = logging.getLogger(__name__)

POLL_S = 0.2
# Before a peer has authenticated, only a small handshake frame is read from it.
PRE_AUTH_MAX_FRAME_BYTES = 64 * 1024


@dataclass(frozen=True)
class Deadline:
    """What a connection must have done by ``at`` (``time.monotonic()``), else it is closed
    with a fatal ``code`` error."""

    at: float
    code: str
    message: str


class Connection:
    """Serves one accepted socket until the peer leaves, fails, or ``stop`` is set."""

    def __init__(
        self,
        conn: socket.socket,
        conn_id: int,
        config: ServerConfig,
        handler: RequestHandler,
        stop: threading.Event,
    ):
        self.conn = conn
        self.conn_id = conn_id
        self.config = config
        self.handler = handler
        self.stop = stop

    def _deadlines(self, accepted: float) -> dict[str, Deadline]:
        """What a new connection must have done by when (see the module doc)."""
        cfg = self.config
        deadlines = {"handshake": Deadline(
            accepted + cfg.handshake_timeout_s, "handshake_timeout",
            f"no complete frame within handshake_timeout_s={cfg.handshake_timeout_s} of "
            "connecting",
        )}
        if cfg.secret is not None:
            deadlines["auth"] = Deadline(
                accepted + cfg.auth_timeout_s, "auth_timeout",
                f"not authenticated within auth_timeout_s={cfg.auth_timeout_s} of connecting "
                "(an 'auth' frame, then a frame with a valid tag)",
            )
        return deadlines

    def serve(self) -> None:
        conn, conn_id, cfg = self.conn, self.conn_id, self.config
        session = None  # created at the first (authenticated) request that needs one
        auth = None
        pending = self._deadlines(time.monotonic())
        last_frame = time.monotonic()
        try:
            conn.settimeout(cfg.frame_timeout_s)  # for the replies; frames have deadlines
            while not self.stop.is_set():
                now = time.monotonic()
                due = min(pending.values(), key=lambda d: d.at, default=None)
                if due is None and cfg.idle_timeout_s is not None:
                    due = Deadline(last_frame + cfg.idle_timeout_s, "idle_timeout",
                                   f"no request within idle_timeout_s={cfg.idle_timeout_s}")
                if due is not None and now >= due.at:
                    log.warning("connection %d: %s: %s", conn_id, due.code, due.message)
                    send_error(conn, None, due.code, due.message, True, auth)
                    drain(conn, PRE_AUTH_MAX_FRAME_BYTES, timeout_s=0.2)
                    break
                wait = POLL_S if due is None else min(POLL_S, due.at - now)
                readable, _, _ = select.select([conn], [], [], wait)
                if not readable:
                    continue
                before_auth = cfg.secret is not None and auth is None
                limit = PRE_AUTH_MAX_FRAME_BYTES if before_auth else cfg.max_frame_bytes
                # A frame, once begun, must be in whole within frame_timeout_s (and before any
                # pending deadline): bytes trickled in one by one do not keep it open.
                frame_due = min(
                    [Deadline(now + cfg.frame_timeout_s, "frame_timeout",
                              f"frame not complete within frame_timeout_s={cfg.frame_timeout_s}"),
                     *pending.values()],
                    key=lambda d: d.at,
                )
                try:
                    msg = wire.recv_message(
                        conn, limit, min(limit, cfg.max_header_bytes), auth=auth,
                        deadline=frame_due.at,
                    )
                except TimeoutError:
                    continue
                except wire.ConnectionClosed:
                    break
                except wire.WireError as exc:
                    code, message = exc.code, exc.message
                    if code == "truncated_frame" and message.startswith("timed out"):
                        code, message = frame_due.code, f"{frame_due.message} ({message})"
                    log.warning("connection %d: %s: %s", conn_id, code, message)
                    fatal = exc.fatal or before_auth
                    send_error(conn, exc.request_id, code, message, fatal, auth)
                    if fatal:
                        drain(conn, limit)
                        break
                    continue
                last_frame = time.monotonic()
                pending.pop("handshake", None)
                if before_auth:
                    auth = self._authenticate(msg)
                    if auth is None:
                        break
                    continue
                pending.pop("auth", None)
                received = time.perf_counter()
                session, reply, close = self.handler.handle(msg, session, conn_id, received)
                try:
                    wire.send_message(conn, *reply, request_id=msg.id, auth=auth)
                except OSError as exc:
                    log.warning("connection %d: cannot send the reply (%s)", conn_id, exc)
                    break
                if close:
                    break
            else:  # shutdown: say so, so that the client knows why the connection ends
                send_error(conn, None, "server_shutdown", "the policy server is shutting "
                           "down; reconnect when it is back", True, auth)
        except (OSError, ValueError) as exc:  # peer reset, or the socket closed at shutdown
            log.info("connection %d ended: %s", conn_id, exc)
        finally:
            self.handler.closed(session, conn_id)

    def _authenticate(self, msg: wire.Message) -> frame_auth.FrameAuth | None:
        """Answer the handshake frame ``msg`` (:mod:`.frame_auth`); None when the peer failed
        it (then close)."""
        conn = self.conn
        try:
            if msg.type != "auth":
                raise RequestError(
                    "auth_required",
                    "this server requires a shared secret: the first frame must be 'auth' "
                    "(PolicyClient(..., secret=...))",
                )
            try:
                nonce = frame_auth.parse_nonce(msg.fields.get("client_nonce"), "client_nonce")
            except ValueError as exc:
                raise RequestError("bad_request", str(exc)) from None
        except RequestError as exc:
            log.warning("connection %d refused: %s: %s", self.conn_id, exc.code, exc.message)
            send_error(conn, msg.id, exc.code, exc.message, True)
            drain(conn, PRE_AUTH_MAX_FRAME_BYTES)
            return None
        server_nonce = frame_auth.new_nonce()
        auth = frame_auth.FrameAuth(self.config.secret, nonce, server_nonce, side="server")
        fields = {"server_nonce": server_nonce.hex(), "proof": auth.proof().hex()}
        wire.send_message(conn, "auth", fields, request_id=msg.id)
        return auth


def drain(conn: socket.socket, max_bytes: int, timeout_s: float = 1.0) -> None:
    """Half-close, then read what the peer still sends (bounded) before closing.

    Closing with unread data makes the kernel reset the connection, which can destroy
    the error reply before the peer reads it.
    """
    try:
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(timeout_s)
        deadline = time.monotonic() + timeout_s
        drained = 0
        while drained < max_bytes and time.monotonic() < deadline:
            chunk = conn.recv(65536)
            if not chunk:
                break
            drained += len(chunk)
    except OSError:
        pass


def send_error(conn, request_id, code: str, message: str, fatal: bool, auth=None) -> None:
    try:
        wire.send_message(
            conn,
            "error",
            {"code": code, "message": message, "fatal": fatal},
            request_id=request_id,
            auth=auth,
        )
    except OSError:
        pass
