"""Robot-side client of the policy server (:mod:`diffpour.real_world.serving.server`).

    client = PolicyClient("127.0.0.1", 5555, timeout=2.0)
    info = client.hello()                   # the policy's shape_meta, steps, control rate
    client.check_compatible(shape_meta, n_action_steps=6, control_hz=10.0)
    client.reset()                          # start of an episode
    actions, info = client.act({"camera_0": frame_hwc_uint8, "robot_state": q, ...})

Connection behaviour: the client connects on the first call. When a request fails on the
network (refused, reset, closed, or no reply within ``timeout`` seconds) the client closes
its socket and raises :class:`PolicyConnectionError` (:class:`PolicyTimeoutError` for a
timeout); the request is NOT sent again, because an action chunk computed for an old
observation must not reach the robot late. The next call connects again and, if a
``hello`` was done before, resumes the server-side session (its observation history)
when the server still holds it (``client.resumed`` tells). A connection the server ended
between two requests (its ``idle_timeout``, a shutdown or restart: the server sends nothing
unasked but a last error before it closes) is noticed before the next request is sent, and
that request goes out on a new connection (``client.reconnects`` counts them); a server that
is not back yet raises :class:`PolicyConnectionError` ("cannot connect"). Error replies of the
server raise :class:`PolicyServerError` with the server's code and message; the connection
stays open unless the server marks the error fatal.

With a shared ``secret`` every connection starts with the handshake of :mod:`.frame_auth`
and every frame carries an HMAC tag. The client refuses a server that cannot prove it holds
the same secret, or that runs without one: actions must come from the policy server only.

:class:`~.safe_client.SafePolicyClient` adds the robot side's safety layer (action filter,
watchdog) on top of this client.
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from diffpour.real_world.serving import frame_auth, wire


class PolicyClientError(RuntimeError):
    """Base class of the client's errors."""


class PolicyConnectionError(PolicyClientError, ConnectionError):
    """The server cannot be reached or the connection broke during a request."""


class PolicyTimeoutError(PolicyConnectionError, TimeoutError):
    """No reply within the client's timeout."""


class PolicyServerError(PolicyClientError):
    """The server refused a request; ``code`` names the reason (e.g. ``bad_observation``)."""

    def __init__(self, code: str, message: str, fatal: bool = False):
        super().__init__(f"policy server: {code}: {message}")
        self.code = code
        self.message = message
        self.fatal = fatal


class PolicyClient:
    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 5555,
        timeout: float = 5.0,
        connect_timeout: float | None = None,
        max_frame_bytes: int = wire.DEFAULT_MAX_FRAME_BYTES,
        secret: str | bytes | None = None,
    ):
        self._secret = None if secret is None else frame_auth.check_secret(secret)
        self._auth: frame_auth.FrameAuth | None = None
        self.host = host
        self.port = int(port)
        self.timeout = float(timeout)
        self.connect_timeout = float(connect_timeout if connect_timeout is not None else timeout)
        self.max_frame_bytes = int(max_frame_bytes)
        self.server_info: dict[str, Any] | None = None
        self.session: str | None = None
        self.resumed = False
        self.reconnects = 0
        self._sock: socket.socket | None = None
        self._connected_before = False
        self._next_id = 0

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> None:
        """Open the connection (done by every call when needed); resume the session."""
        if self._sock is not None:
            return
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        except TimeoutError as exc:
            raise PolicyTimeoutError(
                f"cannot connect to {self.host}:{self.port} within {self.connect_timeout} s"
            ) from exc
        except OSError as exc:
            raise PolicyConnectionError(
                f"cannot connect to {self.host}:{self.port}: {exc}"
            ) from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(self.timeout)
        self._sock = sock
        self.reconnects += self._connected_before
        self._connected_before = True
        if self._secret is not None:
            self._authenticate()
        if self.session is not None:
            self._hello(resume=self.session)

    def _authenticate(self) -> None:
        """The handshake of :mod:`.frame_auth`: from here on every frame is tagged."""
        nonce = frame_auth.new_nonce()
        try:
            reply = self._request("auth", {"client_nonce": nonce.hex()})
        except PolicyServerError:  # e.g. a server without a secret: never talk to it
            self._drop_connection()
            raise
        where = f"{self.host}:{self.port}"
        try:
            server_nonce = frame_auth.parse_nonce(reply.fields.get("server_nonce"), "server_nonce")
        except ValueError as exc:
            self._drop_connection()
            raise PolicyConnectionError(f"bad 'auth' reply from {where}: {exc}") from None
        auth = frame_auth.FrameAuth(self._secret, nonce, server_nonce, side="client")
        if not auth.check_proof(reply.fields.get("proof")):
            self._drop_connection()
            raise PolicyConnectionError(
                f"the server at {where} cannot prove it holds the shared secret: the two "
                "sides were given different secrets (or it is not the policy server)"
            )
        self._auth = auth

    def close(self) -> None:
        """End the session on the server (best effort) and close the connection."""
        self._drop_if_ended_by_server()  # no new connection just to say bye
        if self._sock is None:
            self.session = None
            return
        try:
            self._request("bye")
        except PolicyClientError:
            pass
        self._drop_connection()
        self.session = None

    def _drop_if_ended_by_server(self) -> None:
        """Drop the connection when the server has ended it since the last reply.

        Between replies the server sends nothing but a last error before it closes, so a
        connection with anything to read (that error, or the end of the stream) is over.
        """
        if self._sock is None:
            return
        try:
            readable, _, _ = select.select([self._sock], [], [], 0)
        except (OSError, ValueError):  # a socket that broke meanwhile
            readable = [self._sock]
        if readable:
            self._drop_connection()

    def _drop_connection(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._auth = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ requests
    def _request(
        self,
        msg_type: str,
        fields: Mapping[str, Any] | None = None,
        arrays: Mapping[str, Any] | None = None,
        timeout: float | None = None,
    ) -> wire.Message:
        self._drop_if_ended_by_server()
        self.connect()
        self._next_id += 1
        request_id = self._next_id
        where = f"{self.host}:{self.port}"
        timeout = self.timeout if timeout is None else float(timeout)
        sock, auth = self._sock, self._auth
        try:
            sock.settimeout(timeout)
            wire.send_message(sock, msg_type, fields, arrays, request_id=request_id, auth=auth)
            reply = wire.recv_message(sock, self.max_frame_bytes, auth=auth)
        except TimeoutError as exc:
            self._drop_connection()
            raise PolicyTimeoutError(
                f"no reply from {where} to {msg_type!r} within {timeout} s"
            ) from exc
        except wire.WireError as exc:
            self._drop_connection()
            raise PolicyConnectionError(f"bad reply from {where}: {exc.code}: {exc}") from exc
        except OSError as exc:  # includes wire.ConnectionClosed
            self._drop_connection()
            raise PolicyConnectionError(
                f"connection to {where} lost during {msg_type!r}: {exc}"
            ) from exc
        if reply.type == "error":
            fatal = bool(reply.fields.get("fatal", False))
            if fatal:
                self._drop_connection()
            raise PolicyServerError(
                str(reply.fields.get("code", "error")), str(reply.fields.get("message", "")), fatal
            )
        if reply.id != request_id:
            self._drop_connection()
            raise PolicyConnectionError(
                f"reply from {where} answers request {reply.id}, expected {request_id}"
            )
        return reply

    def _hello(self, resume: str | None) -> dict[str, Any]:
        reply = self._request("hello", {"session": resume})
        self.server_info = dict(reply.fields)
        self.session = reply.fields.get("session")
        self.resumed = bool(reply.fields.get("resumed", False))
        return self.server_info

    def hello(self) -> dict[str, Any]:
        """The server's description of its policy (shape_meta, obs_format, steps, rate)."""
        if self._sock is None and self.session is not None:
            self.connect()  # reconnects with a hello that resumes the session
            return self.server_info
        self.connect()
        return self._hello(resume=self.session)

    def reset(self) -> None:
        """Clear the observation history (call at the start of every episode)."""
        self._request("reset")

    def act(
        self,
        obs: Mapping[str, Any],
        seed: int | None = None,
        num_inference_steps: int | None = None,
        return_action_pred: bool = False,
        timeout: float | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Send one observation step (or a history) and get the action chunk.

        Returns ``(actions (n_action_steps, Da) float32, info)``; ``info`` holds the
        server's fields (``inference_ms``, ``server_ms``, ``obs_timestamp``,
        ``obs_out_of_range``, ...), ``round_trip_ms`` measured here and ``action_pred`` when
        asked for. ``timeout`` replaces the client's own for this request.
        """
        if not isinstance(obs, Mapping):
            raise TypeError(f"obs must be a dict of arrays, found {type(obs).__name__}")
        arrays = {}
        for key, value in obs.items():
            array = np.asarray(value)
            if array.dtype.name not in wire.ALLOWED_DTYPES:
                raise TypeError(
                    f"obs['{key}']: dtype {array.dtype} cannot be sent; use a numeric array"
                )
            arrays[key] = array
        fields: dict[str, Any] = {}
        if seed is not None:
            fields["seed"] = int(seed)
        if num_inference_steps is not None:
            fields["num_inference_steps"] = int(num_inference_steps)
        if return_action_pred:
            fields["return_action_pred"] = True
        began = time.perf_counter()
        reply = self._request("act", fields, arrays, timeout=timeout)
        round_trip_ms = (time.perf_counter() - began) * 1e3
        if "action" not in reply.arrays:
            raise PolicyConnectionError(f"reply to 'act' has no action array: {reply.fields}")
        info = dict(reply.fields, round_trip_ms=round_trip_ms)
        if "action_pred" in reply.arrays:
            info["action_pred"] = reply.arrays["action_pred"]
        return reply.arrays["action"], info

    # ------------------------------------------------------------------ checks
    def check_compatible(
        self,
        shape_meta: Mapping | None = None,
        n_obs_steps: int | None = None,
        n_action_steps: int | None = None,
        control_hz: float | None = None,
    ) -> None:
        """Raise ValueError listing every way the served policy differs from what is given."""
        info = self.server_info if self.server_info is not None else self.hello()
        problems = []
        if shape_meta is not None:
            for key, expected in _shape_summary(shape_meta).items():
                found = _shape_summary(info["shape_meta"]).get(key)
                if found != expected:
                    problems.append(f"'{key}': expected shape {expected}, served {found}")
            extra = set(_shape_summary(info["shape_meta"])) - set(_shape_summary(shape_meta))
            problems += [f"'{key}': served policy needs it, not given" for key in sorted(extra)]
        for name, expected in (
            ("n_obs_steps", n_obs_steps),
            ("n_action_steps", n_action_steps),
            ("control_hz", control_hz),
        ):
            if expected is not None and info.get(name) != expected:
                problems.append(f"{name}: expected {expected}, served {info.get(name)}")
        if problems:
            raise ValueError(
                f"the policy served at {self.host}:{self.port} does not fit: " + "; ".join(problems)
            )


def _shape_summary(shape_meta: Mapping) -> dict[str, list[int]]:
    summary = {key: [int(d) for d in m["shape"]] for key, m in shape_meta["obs"].items()}
    summary["action"] = [int(d) for d in shape_meta["action"]["shape"]]
    return summary
