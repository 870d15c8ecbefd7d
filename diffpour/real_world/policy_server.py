"""Serve a trained policy's action chunks to a robot over TCP (frames of :mod:`.wire`).

The robot side sends one observation per control step (or a whole history); the server
keeps the last ``n_obs_steps`` observations of each client session, runs ``predict_action``
under a lock (one accelerator, one policy) and replies with the chunk of
``n_action_steps`` actions plus the inference time and the observation timestamp it answers.

Requests (``type`` / ``fields`` / arrays) and replies:

``hello``  ``{"session": id?}`` -> the policy's description (:meth:`PolicyServer.describe`)
           and the session id; a known id resumes that session's history (reconnects).
``reset``  clear the session's history (start of an episode); reseeds a server ``seed``.
``act``    arrays = observation, ``{"seed": int?, "num_inference_steps": int?,
           "return_action_pred": bool?}`` -> arrays ``action`` (n_action_steps, Da) float32
           [+ ``action_pred`` (horizon, Da)], fields ``inference_ms``, ``server_ms``,
           ``obs_timestamp``, ...
``bye``    end the session; the server closes the connection.
``auth``   ``{"client_nonce": hex}`` -> ``{"server_nonce", "proof"}``: the handshake of
           :mod:`.frame_auth`, the first frame on a server with a shared ``secret``.

Observation format (the camera / dataset layout, see ``describe()["obs_format"]``): an
``rgb`` key of shape_meta shape [C, H, W] is uint8 (H, W, C); a ``low_dim`` key of shape
[D] is any real dtype (D,) (sent as float32 ideally). One step has exactly that shape and
is appended to the history; a leading time axis (T, ...) is a whole history and replaces it.
Until ``n_obs_steps`` steps have arrived the oldest one is repeated (as the rollouts do).
An optional ``timestamp`` array (a scalar, or (T,) for a history) is echoed back as
``obs_timestamp``; observations older than the last one are refused. Keys the policy does
not use are ignored (listed in the reply).

The reply to ``act`` also counts, per low-dim key, the values of the newest step beyond the
range the policy's normalizer was fitted on by more than ``obs_range_margin`` (normalized
units): ``obs_out_of_range``, what the robot side's watchdog holds position on.

Every problem gets an ``error`` reply ``{"code", "message", "fatal"}``; only a fatal one
(bad frame prefix, oversized or truncated frame, failed authentication, a session taken over
by another connection, a missed deadline, the server shutting down) closes the connection.
Other clients are never affected.

Deadlines, so that no peer holds one of the ``max_connections`` slots by saying nothing or
trickling bytes: a connection's first whole frame must be in within ``handshake_timeout_s``
(5 s) of connecting (``handshake_timeout``); with a secret it must also have authenticated (the
``auth`` frame, then a frame with a valid tag) within ``auth_timeout_s`` (``auth_timeout``);
a frame, once its first byte is in, must be complete within ``frame_timeout_s``
(``frame_timeout``; before a handshake deadline, that one); a connection that sends no frame
for ``idle_timeout_s`` (60 s; None: never) is closed (``idle_timeout``); the session stays,
and :class:`~.policy_client.PolicyClient` reconnects and resumes it on its next call.

Access: the server binds loopback by default. Any other address needs a shared ``secret``
(every connection authenticates, every frame carries an HMAC tag: :mod:`.frame_auth`), or
``insecure=True`` said explicitly. Sessions belong to one connection at a time: a request on a
session holds the session's lock, so a reconnect that resumes it (a ``hello`` with its id from
another connection) waits for the request in progress, and the connection it was taken from
is refused from then on.
"""

from __future__ import annotations

import ipaddress
import logging
import select
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from diffpour.common.config import to_plain
from diffpour.dataset.pouring_image_dataset import frames_to_tensor
from diffpour.dataset.shape_meta import ObsSpec, parse_shape_meta
from diffpour.force.gravity import check_torque_representation, torque_observation
from diffpour.real_world import frame_auth, wire

log = logging.getLogger(__name__)

DEFAULT_CONTROL_HZ = 10.0
TIMESTAMP_KEY = "timestamp"
POLL_S = 0.2
MAX_SEED = 2**63 - 1
# Before a peer has authenticated, only a small handshake frame is read from it.
PRE_AUTH_MAX_FRAME_BYTES = 64 * 1024
SESSION_REQUESTS = ("hello", "reset", "act", "bye")


@dataclass(frozen=True)
class Deadline:
    """What a connection must have done by ``at`` (``time.monotonic()``), else it is closed
    with a fatal ``code`` error."""

    at: float
    code: str
    message: str


class RequestError(Exception):
    """A request the server refuses; becomes an ``error`` reply (``fatal``: and the
    connection is closed)."""

    def __init__(self, code: str, message: str, fatal: bool = False):
        super().__init__(message)
        self.code = code
        self.message = message
        self.fatal = fatal


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` stands for is a loopback one ('' and 0.0.0.0 are not)."""
    if not host:
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except socket.gaierror as exc:
        raise ValueError(f"host {host!r} does not resolve: {exc}") from None
    return all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


# ---------------------------------------------------------------------- observations
def wire_step_shape(spec: ObsSpec) -> tuple[int, ...]:
    """Shape of one step of ``spec`` on the wire: rgb frames are (H, W, C)."""
    if spec.type == "rgb":
        c, h, w = spec.shape
        return (h, w, c)
    return spec.shape


def obs_format(specs: list[ObsSpec]) -> dict[str, dict[str, Any]]:
    return {
        s.key: {
            "type": s.type,
            "dtype": "uint8" if s.type == "rgb" else "float32",
            "shape": list(wire_step_shape(s)),
        }
        for s in specs
    }


def _fmt(shape) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ")"


def _brief(values: np.ndarray, limit: int = 16) -> str:
    """Values for a one-line error message: all of them when few, else their count."""
    values = np.asarray(values)
    if values.size <= limit:
        return str(values.tolist())
    return f"{values.size} values of shape {_fmt(values.shape)}"


@dataclass
class CheckedObservation:
    """Observation steps per key, each (T, *wire step shape), in the history's dtype."""

    steps: dict[str, np.ndarray]
    n_steps: int
    is_history: bool
    timestamps: np.ndarray | None
    ignored_keys: list[str]


def check_observation(arrays: Mapping[str, np.ndarray], specs: list[ObsSpec]) -> CheckedObservation:
    """Validate a received observation against the policy's shape_meta.

    Raises :class:`RequestError` ("bad_observation") naming the key, expected and found.
    """

    def fail(message: str) -> RequestError:
        return RequestError("bad_observation", message)

    missing = [s.key for s in specs if s.key not in arrays]
    if missing:
        expected = ", ".join(
            f"'{s.key}' {obs_format([s])[s.key]['dtype']} {_fmt(wire_step_shape(s))}"
            for s in specs
            if s.key in missing
        )
        raise fail(f"observation is missing key(s) {missing} (expected {expected})")
    steps, n_steps, is_history = {}, None, None
    for spec in specs:
        array = arrays[spec.key]
        step_shape = wire_step_shape(spec)
        if array.ndim == len(step_shape) and array.shape == step_shape:
            history, array = False, array[None]
        elif array.ndim == len(step_shape) + 1 and array.shape[1:] == step_shape and len(array):
            history = True
        else:
            raise fail(
                f"observation '{spec.key}': expected shape {_fmt(step_shape)} (one step) or "
                f"(T, {', '.join(map(str, step_shape))}) (a history), found {_fmt(array.shape)}"
            )
        if n_steps is not None and (len(array) != n_steps or history != is_history):
            raise fail(
                f"observation '{spec.key}' has {len(array) if history else 'one'} step(s), "
                f"other keys have {n_steps if is_history else 'one'}; send every key with "
                "the same number of steps"
            )
        n_steps, is_history = len(array), history
        if spec.type == "rgb":
            if array.dtype != np.uint8:
                raise fail(
                    f"observation '{spec.key}': rgb frames must be uint8 (H, W, C), "
                    f"found dtype {array.dtype}"
                )
            steps[spec.key] = array
        else:
            if array.dtype == np.bool_:
                raise fail(f"observation '{spec.key}': expected real numbers, found bool")
            values = array.astype(np.float32)
            finite = np.isfinite(values)
            if not finite.all():
                where = tuple(int(i) for i in np.argwhere(~finite)[0])
                raise fail(f"observation '{spec.key}' holds NaN or Inf ({int((~finite).sum())} "
                           f"value(s), the first at index {where}): {_brief(values)}")
            steps[spec.key] = values
    timestamps = None
    if TIMESTAMP_KEY in arrays:
        ts = np.asarray(arrays[TIMESTAMP_KEY], dtype=np.float64).reshape(-1)
        if len(ts) != n_steps or not np.isfinite(ts).all():
            raise fail(
                f"observation 'timestamp': expected {n_steps} finite value(s) (one per step), "
                f"found {_brief(arrays[TIMESTAMP_KEY])}"
            )
        if (np.diff(ts) < 0).any():
            raise fail(f"observation 'timestamp' of a history must not decrease: {_brief(ts)}")
        timestamps = ts
    known = {s.key for s in specs} | {TIMESTAMP_KEY}
    ignored = sorted(k for k in arrays if k not in known)
    return CheckedObservation(steps, int(n_steps), bool(is_history), timestamps, ignored)


# ---------------------------------------------------------------------- sessions
@dataclass
class Session:
    """One robot's observation history (the last ``n_obs_steps`` steps) and sampler state."""

    id: str
    n_obs_steps: int
    seed: int | None = None
    device: torch.device = torch.device("cpu")
    history: dict[str, deque] = field(default_factory=dict)
    last_timestamp: float | None = None
    n_received: int = 0
    owner: int | None = None
    last_used: float = field(default_factory=time.monotonic)
    generator: torch.Generator | None = None
    # Held by every request on the session and by a change of owner (see the module doc).
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.history = {}
        self.last_timestamp = None
        self.n_received = 0
        self.generator = None
        if self.seed is not None:
            self.generator = torch.Generator(device=self.device).manual_seed(self.seed)

    def add(self, obs: CheckedObservation) -> None:
        if obs.timestamps is not None and not obs.is_history and self.last_timestamp is not None:
            if obs.timestamps[0] < self.last_timestamp:
                raise RequestError(
                    "stale_observation",
                    f"observation timestamp {float(obs.timestamps[0])!r} is older than the last "
                    f"one ({self.last_timestamp!r}); send reset to start a new episode",
                )
        if obs.is_history or not self.history:
            self.history = {k: deque(maxlen=self.n_obs_steps) for k in obs.steps}
            self.n_received = 0
            # Too short a history: repeat its oldest step.
            pad = max(0, self.n_obs_steps - obs.n_steps)
            for key, values in obs.steps.items():
                self.history[key].extend([values[0].copy()] * pad)
        for key, values in obs.steps.items():
            self.history[key].extend(v.copy() for v in values[-self.n_obs_steps :])
        self.n_received += obs.n_steps
        if obs.timestamps is not None:
            self.last_timestamp = float(obs.timestamps[-1])

    def stacked(self) -> dict[str, np.ndarray]:
        return {key: np.stack(list(steps)) for key, steps in self.history.items()}


class SessionStore:
    """Sessions by id; detached ones stay ``ttl_s`` seconds so a reconnect can resume.

    Lock order: a session's lock, then the store's lock (never the other way round).
    """

    def __init__(
        self,
        n_obs_steps: int,
        seed: int | None,
        device: torch.device,
        ttl_s: float,
        max_sessions: int,
    ):
        self.n_obs_steps = n_obs_steps
        self.seed = seed
        self.device = device
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sessions)

    def _evict(self) -> None:
        now = time.monotonic()
        detached = [s for s in self._sessions.values() if s.owner is None]
        for session in detached:
            if now - session.last_used > self.ttl_s:
                del self._sessions[session.id]
        detached = sorted(
            (s for s in self._sessions.values() if s.owner is None), key=lambda s: s.last_used
        )
        while len(self._sessions) >= self.max_sessions and detached:
            del self._sessions[detached.pop(0).id]

    def create(self, owner: int) -> Session:
        with self._lock:
            self._evict()
            session = Session(
                uuid.uuid4().hex, self.n_obs_steps, self.seed, self.device, owner=owner
            )
            self._sessions[session.id] = session
            return session

    def resume(self, session_id: str, owner: int) -> Session | None:
        """Attach a known session to connection ``owner`` (taking it from another one).

        Waits for a request in progress on the session to finish first.
        """
        with self._lock:
            session = self._sessions.get(session_id)
        if session is None:
            return None
        with session.lock, self._lock:
            if self._sessions.get(session_id) is not session:  # evicted or dropped meanwhile
                return None
            session.owner = owner
            session.last_used = time.monotonic()
        return session

    def detach(self, session: Session, owner: int) -> None:
        with session.lock, self._lock:
            if session.owner == owner:
                session.owner = None
                session.last_used = time.monotonic()

    def drop(self, session: Session, owner: int) -> None:
        """Forget ``session`` unless another connection has taken it over."""
        with self._lock:
            if session.owner == owner:
                self._sessions.pop(session.id, None)


# ---------------------------------------------------------------------- policy loading
@dataclass
class LoadedPolicy:
    policy: torch.nn.Module
    shape_meta: dict
    control_hz: float | None
    source: str
    torque_representation: str = "raw"


def load_policy_from_checkpoint(
    checkpoint_path: str | Path, use_ema: bool = True, device: str = "auto"
) -> LoadedPolicy:
    """The checkpoint's policy (EMA weights by default) on ``device``, as it was trained.

    ``control_hz`` is the task's ``control_hz`` (or its env runner's) when the run config
    names one, else None.
    """
    from omegaconf import OmegaConf

    from diffpour.common.checkpoint import load_checkpoint
    from diffpour.policy.loading import config_from_checkpoint, load_policy
    from diffpour.workspace.config_util import resolve_device

    source = f"checkpoint {checkpoint_path}"
    checkpoint = load_checkpoint(checkpoint_path)
    cfg = config_from_checkpoint(checkpoint)
    policy = load_policy(checkpoint, cfg, use_ema=use_ema, source=source)
    resolved = config_from_checkpoint(checkpoint, resolved=True)
    control_hz = None
    for key in ("task.control_hz", "task.env_runner.control_hz"):
        value = OmegaConf.select(resolved, key, default=None)
        if value is not None:
            control_hz = float(value)
            break
    target = resolve_device(device)
    if next(iter(policy.parameters())).device != target:
        policy = policy.to(target)
    return LoadedPolicy(
        policy=policy,
        shape_meta=OmegaConf.to_container(cfg.shape_meta, resolve=True),  # set by load_policy
        control_hz=control_hz,
        source=source,
        torque_representation=str(cfg.obs.get("torque_representation", "raw")),
    )


# ---------------------------------------------------------------------- server
def _optional_int(fields: Mapping, key: str, low: int, high: int) -> int | None:
    value = fields.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise RequestError(
            "bad_request", f"'{key}' must be an integer in [{low}, {high}], found {value!r}"
        )
    return value


class PolicyServer:
    """TCP server of one policy; a thread per connection, one lock around the policy.

    ``policy`` offers ``predict_action(obs, generator=, num_inference_steps=)`` and the
    attributes of DiffusionUnetHybridImagePolicy (``n_obs_steps``, ``n_action_steps``,
    ``horizon``, ``obs_shapes``...); ``shape_meta`` is the one it was built with.
    ``port=0`` binds an ephemeral port (see :attr:`address` after :meth:`start`).
    ``seed`` makes every session's samples reproducible (a generator per session, reseeded
    at ``reset``); a request's own ``seed`` overrides it for that request.
    """

    def __init__(
        self,
        policy: torch.nn.Module,
        shape_meta: Mapping,
        host: str = "127.0.0.1",
        port: int = 0,
        control_hz: float | None = None,
        num_inference_steps: int | None = None,
        seed: int | None = None,
        max_frame_bytes: int = wire.DEFAULT_MAX_FRAME_BYTES,
        max_header_bytes: int = wire.DEFAULT_MAX_HEADER_BYTES,
        frame_timeout_s: float = 30.0,
        session_ttl_s: float = 300.0,
        max_sessions: int = 64,
        max_connections: int = 16,
        name: str | None = None,
        torque_representation: str = "raw",
        secret: str | bytes | None = None,
        insecure: bool = False,
        auth_timeout_s: float = 5.0,
        obs_range_margin: float | None = 1.0,
        handshake_timeout_s: float = 5.0,
        idle_timeout_s: float | None = 60.0,
    ):
        self.secret = None if secret is None else frame_auth.check_secret(secret)
        if self.secret is None and not is_loopback(host):
            if not insecure:
                raise ValueError(
                    f"host={host!r} is not a loopback address: anyone who reaches the port could "
                    "command the robot. Give a shared secret (secret=..., or the "
                    "DIFFPOUR_POLICY_SECRET environment variable for serve_policy), or, on a "
                    "network you trust, insecure=true"
                )
            log.warning("serving on %r without a secret (insecure=true): anyone who reaches "
                        "the port can command the robot", host)
        if obs_range_margin is not None and not obs_range_margin >= 0:
            raise ValueError(f"obs_range_margin must be >= 0 or None, found {obs_range_margin!r}")
        self.obs_range_margin = obs_range_margin
        for setting, value in (("auth_timeout_s", auth_timeout_s),
                               ("frame_timeout_s", frame_timeout_s),
                               ("handshake_timeout_s", handshake_timeout_s)):
            if not value > 0:
                raise ValueError(f"{setting} must be > 0, found {value!r}")
        if idle_timeout_s is not None and not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s must be > 0 or None, found {idle_timeout_s!r}")
        self.auth_timeout_s = float(auth_timeout_s)
        self.handshake_timeout_s = float(handshake_timeout_s)
        self.idle_timeout_s = None if idle_timeout_s is None else float(idle_timeout_s)
        self.torque_representation = check_torque_representation(torque_representation)
        self.policy = policy.eval()
        self.shape_meta = to_plain(shape_meta)
        self.specs, action_shape = parse_shape_meta(self.shape_meta)
        self.action_dim = int(action_shape[0])
        self.n_obs_steps = int(policy.n_obs_steps)
        self.n_action_steps = int(policy.n_action_steps)
        self.control_hz = float(control_hz) if control_hz is not None else DEFAULT_CONTROL_HZ
        self.max_train_steps = int(getattr(policy, "num_train_timesteps", 10**6))
        self.num_inference_steps = None
        if num_inference_steps is not None:
            try:
                self.num_inference_steps = self._check_steps(int(num_inference_steps))
            except RequestError as exc:
                raise ValueError(exc.message) from None
        policy_shapes = getattr(policy, "obs_shapes", None)
        served_shapes = {s.key: s.shape for s in self.specs}
        if policy_shapes is not None and dict(policy_shapes) != served_shapes:
            raise ValueError(
                f"shape_meta observations {served_shapes} differ from the policy's "
                f"{dict(policy_shapes)}"
            )
        if seed is not None and not 0 <= int(seed) <= MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], found {seed}")
        self.host = host
        self.port = int(port)
        self.max_frame_bytes = int(max_frame_bytes)
        self.max_header_bytes = int(max_header_bytes)
        self.frame_timeout_s = float(frame_timeout_s)
        self.max_connections = int(max_connections)
        self.name = name or type(policy).__name__
        self.sessions = SessionStore(
            self.n_obs_steps,
            None if seed is None else int(seed),
            self.device,
            float(session_ttl_s),
            int(max_sessions),
        )
        self._policy_lock = threading.Lock()
        self._stop = threading.Event()
        self._listener: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._connections: dict[int, tuple[socket.socket, threading.Thread]] = {}
        self._connections_lock = threading.Lock()
        self._next_connection = 0
        self.address: tuple[str, int] | None = None

    @classmethod
    def from_checkpoint(
        cls, checkpoint_path: str | Path, use_ema: bool = True, device: str = "auto",
        control_hz: float | None = None, **kwargs,
    ) -> PolicyServer:
        """A server of a checkpoint's policy; ``control_hz=None`` takes the task's rate."""
        loaded = load_policy_from_checkpoint(checkpoint_path, use_ema=use_ema, device=device)
        return cls(
            loaded.policy, loaded.shape_meta,
            control_hz=control_hz if control_hz is not None else loaded.control_hz,
            name=f"{type(loaded.policy).__name__} ({loaded.source})",
            torque_representation=loaded.torque_representation, **kwargs,
        )

    @property
    def device(self) -> torch.device:
        try:
            return next(iter(self.policy.parameters())).device
        except StopIteration:
            return torch.device("cpu")

    def _check_steps(self, steps: int) -> int:
        if not 1 <= steps <= self.max_train_steps:
            raise RequestError(
                "bad_request",
                f"num_inference_steps must be in [1, {self.max_train_steps}], found {steps}",
            )
        return steps

    def describe(self) -> dict[str, Any]:
        """What the robot side checks before it starts: shapes, steps, rates, limits."""
        policy = self.policy
        return {
            "protocol_version": wire.PROTOCOL_VERSION,
            "policy": self.name,
            "shape_meta": self.shape_meta,
            "obs_format": obs_format(self.specs),
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "horizon": int(getattr(policy, "horizon", self.n_action_steps)),
            "n_latency_steps": int(getattr(policy, "n_latency_steps", 0)),
            "action_dim": self.action_dim,
            "control_hz": self.control_hz,
            "num_inference_steps": self.num_inference_steps
            or int(getattr(policy, "num_inference_steps", 0))
            or None,
            "max_frame_bytes": self.max_frame_bytes,
            "device": str(self.device),
            "authenticated": self.secret is not None,
            "obs_range_margin": self.obs_range_margin,
        }

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> tuple[str, int]:
        """Bind, listen and accept in a background thread; return the bound address."""
        if self._listener is not None:
            raise RuntimeError("the server is already started")
        listener = socket.create_server((self.host, self.port), reuse_port=False)
        listener.settimeout(POLL_S)
        self._listener = listener
        self.address = listener.getsockname()[:2]
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="policy-server-accept", daemon=True
        )
        self._accept_thread.start()
        log.info("serving %s on %s:%d", self.name, *self.address)
        return self.address

    def serve_forever(self) -> None:
        """Block until :meth:`shutdown` (from another thread or a signal handler)."""
        if self._listener is None:
            self.start()
        while not self._stop.wait(POLL_S):
            pass

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop accepting, let requests in progress finish and close every connection."""
        self._stop.set()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout_s)
        if self._listener is not None:
            self._listener.close()
        with self._connections_lock:
            threads = [t for _, t in self._connections.values()]
        deadline = time.monotonic() + timeout_s
        for thread in threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        with self._connections_lock:
            for conn, _ in self._connections.values():
                conn.close()
            self._connections.clear()

    def request_stop(self) -> None:
        """Make :meth:`serve_forever` return (safe in a signal handler)."""
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def __enter__(self) -> PolicyServer:
        if self._listener is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # ------------------------------------------------------------------ connections
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._connections_lock:
                if len(self._connections) >= self.max_connections:
                    self._refuse(
                        conn,
                        "server_busy",
                        f"already {self.max_connections} connections (max_connections)",
                    )
                    continue
                conn_id = self._next_connection
                self._next_connection += 1
                thread = threading.Thread(
                    target=self._serve_connection,
                    args=(conn, conn_id, peer),
                    name=f"policy-server-conn-{conn_id}",
                    daemon=True,
                )
                self._connections[conn_id] = (conn, thread)
            thread.start()

    @staticmethod
    def _refuse(conn: socket.socket, code: str, message: str) -> None:
        try:
            conn.settimeout(1.0)
            wire.send_message(conn, "error", {"code": code, "message": message, "fatal": True})
        except OSError:
            pass
        PolicyServer._drain(conn, 1 << 20, timeout_s=0.2)
        conn.close()

    def _deadlines(self, accepted: float) -> dict[str, Deadline]:
        """What a new connection must have done by when (see the module doc)."""
        deadlines = {"handshake": Deadline(
            accepted + self.handshake_timeout_s, "handshake_timeout",
            f"no complete frame within handshake_timeout_s={self.handshake_timeout_s} of "
            "connecting",
        )}
        if self.secret is not None:
            deadlines["auth"] = Deadline(
                accepted + self.auth_timeout_s, "auth_timeout",
                f"not authenticated within auth_timeout_s={self.auth_timeout_s} of connecting "
                "(an 'auth' frame, then a frame with a valid tag)",
            )
        return deadlines

    def _serve_connection(self, conn: socket.socket, conn_id: int, peer) -> None:
        log.info("connection %d from %s:%d", conn_id, *peer[:2])
        session = None  # created at the first (authenticated) request that needs one
        auth = None
        pending = self._deadlines(time.monotonic())
        last_frame = time.monotonic()
        try:
            conn.settimeout(self.frame_timeout_s)  # for the replies; frames have deadlines
            while not self._stop.is_set():
                now = time.monotonic()
                due = min(pending.values(), key=lambda d: d.at, default=None)
                if due is None and self.idle_timeout_s is not None:
                    due = Deadline(last_frame + self.idle_timeout_s, "idle_timeout",
                                   f"no request within idle_timeout_s={self.idle_timeout_s}")
                if due is not None and now >= due.at:
                    log.warning("connection %d: %s: %s", conn_id, due.code, due.message)
                    self._send_error(conn, None, due.code, due.message, True, auth)
                    self._drain(conn, PRE_AUTH_MAX_FRAME_BYTES, timeout_s=0.2)
                    break
                wait = POLL_S if due is None else min(POLL_S, due.at - now)
                readable, _, _ = select.select([conn], [], [], wait)
                if not readable:
                    continue
                before_auth = self.secret is not None and auth is None
                limit = PRE_AUTH_MAX_FRAME_BYTES if before_auth else self.max_frame_bytes
                # A frame, once begun, must be in whole within frame_timeout_s (and before any
                # pending deadline): bytes trickled in one by one do not keep it open.
                frame_due = min(
                    [Deadline(now + self.frame_timeout_s, "frame_timeout",
                              f"frame not complete within frame_timeout_s={self.frame_timeout_s}"),
                     *pending.values()],
                    key=lambda d: d.at,
                )
                try:
                    msg = wire.recv_message(
                        conn, limit, min(limit, self.max_header_bytes), auth=auth,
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
                    self._send_error(conn, exc.request_id, code, message, fatal, auth)
                    if fatal:
                        self._drain(conn, limit)
                        break
                    continue
                last_frame = time.monotonic()
                pending.pop("handshake", None)
                if before_auth:
                    auth = self._authenticate(conn, conn_id, msg)
                    if auth is None:
                        break
                    continue
                pending.pop("auth", None)
                received = time.perf_counter()
                if session is None and msg.type in SESSION_REQUESTS:
                    session = self.sessions.create(owner=conn_id)
                session, reply, close = self._handle(msg, session, conn_id, received)
                try:
                    wire.send_message(conn, *reply, request_id=msg.id, auth=auth)
                except OSError as exc:
                    log.warning("connection %d: cannot send the reply (%s)", conn_id, exc)
                    break
                if close:
                    break
            else:  # shutdown: say so, so that the client knows why the connection ends
                self._send_error(conn, None, "server_shutdown", "the policy server is shutting "
                                 "down; reconnect when it is back", True, auth)
        except (OSError, ValueError) as exc:  # peer reset, or the socket closed at shutdown
            log.info("connection %d ended: %s", conn_id, exc)
        finally:
            if session is not None:
                self.sessions.detach(session, conn_id)
            with self._connections_lock:
                self._connections.pop(conn_id, None)
            conn.close()
            log.info("connection %d closed", conn_id)

    def _authenticate(
        self, conn: socket.socket, conn_id: int, msg: wire.Message
    ) -> frame_auth.FrameAuth | None:
        """Answer the handshake frame ``msg`` (:mod:`.frame_auth`); None when the peer failed
        it (then close)."""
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
            log.warning("connection %d refused: %s: %s", conn_id, exc.code, exc.message)
            self._send_error(conn, msg.id, exc.code, exc.message, True)
            self._drain(conn, PRE_AUTH_MAX_FRAME_BYTES)
            return None
        server_nonce = frame_auth.new_nonce()
        auth = frame_auth.FrameAuth(self.secret, nonce, server_nonce, side="server")
        fields = {"server_nonce": server_nonce.hex(), "proof": auth.proof().hex()}
        wire.send_message(conn, "auth", fields, request_id=msg.id)
        return auth

    @staticmethod
    def _drain(conn: socket.socket, max_bytes: int, timeout_s: float = 1.0) -> None:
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

    @staticmethod
    def _send_error(conn, request_id, code: str, message: str, fatal: bool, auth=None) -> None:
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

    # ------------------------------------------------------------------ requests
    def _handle(self, msg: wire.Message, session: Session | None, conn_id: int, received: float):
        """(session, (type, fields, arrays), close) for one request."""
        try:
            if msg.type not in SESSION_REQUESTS:
                self._refuse_request(msg.type)
            if msg.type == "hello":  # may switch sessions: takes the locks it needs itself
                session, fields = self._hello(msg, session, conn_id)
                return session, ("hello", fields, None), False
            with session.lock:
                self._check_owner(session, conn_id)
                session.last_used = time.monotonic()
                if msg.type == "reset":
                    session.reset()
                    return session, ("reset", {"session": session.id}, None), False
                if msg.type == "act":
                    fields, arrays = self._act(msg, session, received)
                    return session, ("action", fields, arrays), False
                self.sessions.drop(session, conn_id)  # bye
                return session, ("bye", {}, None), True
        except RequestError as exc:
            fields = {"code": exc.code, "message": exc.message, "fatal": exc.fatal}
            return session, ("error", fields, None), exc.fatal
        except Exception as exc:  # the policy failed: report it, keep serving
            log.exception("request %r of connection %d failed", msg.type, conn_id)
            fields = {
                "code": "internal_error",
                "message": f"{type(exc).__name__}: {exc}",
                "fatal": False,
            }
            return session, ("error", fields, None), False

    def _refuse_request(self, msg_type: str) -> None:
        if msg_type == "auth":
            if self.secret is None:
                raise RequestError(
                    "auth_unavailable",
                    "this server runs without a shared secret (loopback, or insecure=true): "
                    "connect without one",
                )
            raise RequestError("bad_request", "this connection is already authenticated")
        raise RequestError(
            "unknown_type",
            f"unknown message type {msg_type!r}; expected " + ", ".join(SESSION_REQUESTS),
        )

    @staticmethod
    def _check_owner(session: Session, conn_id: int) -> None:
        """Call with the session's lock held."""
        if session.owner != conn_id:
            raise RequestError(
                "session_taken", f"session {session.id} was resumed by another connection",
                fatal=True,
            )

    def _hello(self, msg: wire.Message, session: Session, conn_id: int):
        with session.lock:
            self._check_owner(session, conn_id)
        wanted = msg.fields.get("session")
        if wanted is not None and not isinstance(wanted, str):
            raise RequestError("bad_request", f"'session' must be a string, found {wanted!r}")
        resumed = wanted is not None and wanted == session.id
        if wanted is not None and not resumed:
            previous = self.sessions.resume(wanted, conn_id)  # waits for its request in progress
            if previous is not None:
                self.sessions.drop(session, conn_id)
                session, resumed = previous, True
        fields = self.describe()
        fields.update(session=session.id, resumed=resumed, history_steps=session.n_received)
        return session, fields

    def _act(self, msg: wire.Message, session: Session, received: float):
        seed = _optional_int(msg.fields, "seed", 0, MAX_SEED)
        steps = _optional_int(msg.fields, "num_inference_steps", 1, self.max_train_steps)
        steps = steps or self.num_inference_steps
        obs = check_observation(msg.arrays, self.specs)
        session.add(obs)
        start = time.perf_counter()
        batch = self._policy_input(session.stacked())
        out_of_range = self._out_of_range(batch)
        generator = session.generator
        if seed is not None:
            generator = torch.Generator(device=self.device).manual_seed(seed)
        with self._policy_lock:
            preprocess_ms = (time.perf_counter() - start) * 1e3
            began = time.perf_counter()
            result = self.policy.predict_action(
                batch, generator=generator, num_inference_steps=steps
            )
            action = result["action"][0].float().cpu().numpy()
            inference_ms = (time.perf_counter() - began) * 1e3
        arrays = {"action": action}
        if msg.fields.get("return_action_pred"):
            arrays["action_pred"] = result["action_pred"][0].float().cpu().numpy()
        fields = {
            "session": session.id,
            "obs_timestamp": session.last_timestamp,
            "history_steps": min(session.n_received, self.n_obs_steps),
            "ignored_keys": obs.ignored_keys,
            "obs_out_of_range": out_of_range,
            "seed": seed,
            "num_inference_steps": steps or self.describe()["num_inference_steps"],
            "preprocess_ms": preprocess_ms,
            "inference_ms": inference_ms,
            "server_ms": (time.perf_counter() - received) * 1e3,
        }
        return fields, arrays

    def _out_of_range(self, batch: Mapping[str, torch.Tensor]) -> dict[str, int]:
        """Per low-dim key: values of the newest step beyond the normalizer's fitted range
        by more than obs_range_margin (as the policy sees them, torque representation and
        all)."""
        normalizer = getattr(self.policy, "normalizer", None)
        if self.obs_range_margin is None or normalizer is None:
            return {}
        return {
            spec.key: normalizer[spec.key].count_out_of_range(
                batch[spec.key][:, -1], self.obs_range_margin
            )
            for spec in self.specs
            if spec.type == "low_dim" and spec.key in normalizer
        }

    def _policy_input(self, stacked: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """History (To, wire shape) per key -> policy tensors (1, To, *shape_meta shape)."""
        device = self.device
        batch = {}
        for spec in self.specs:
            values = stacked[spec.key]
            if spec.key == "joint_torque" and self.torque_representation != "raw":
                if "robot_state" not in stacked:
                    raise RequestError(
                        "bad_observation",
                        f"torque_representation={self.torque_representation!r} needs "
                        "'robot_state' (joint positions) in every observation",
                    )
                values = torque_observation(
                    stacked["robot_state"], values, self.torque_representation
                ).astype(np.float32)
            if spec.type == "rgb":
                tensor = frames_to_tensor(values, spec.shape[1:])
            else:
                tensor = torch.from_numpy(values)
            batch[spec.key] = tensor.unsqueeze(0).to(device)
        return batch
