"""The policy server's settings, each listed once with its default and checked here.

:class:`ServerConfig` is what :class:`~.server.PolicyServer` runs with; :class:`ServePolicyConfig`
is the whole ``conf/serve_policy.yaml`` node of the command line: where the policy comes from
(``checkpoint``, ``device``, ``use_ema``, ``secret_file``) and the server's settings. A wrong key
or value is one ``ValueError`` whose message names the key.

Access: the server binds loopback by default. Any other address needs a shared ``secret``
(:mod:`.frame_auth`), or ``insecure=True`` said explicitly.
"""

from __future__ import annotations

import ipaddress
import numbers
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from diffpour.real_world.serving import frame_auth, wire

MAX_SEED = 2**63 - 1
MAX_PORT = 65535
# Keys of the serve_policy node that are not server settings.
SOURCE_KEYS = ("checkpoint", "device", "use_ema", "secret_file")
# Keys Hydra may leave in a node loaded as it is.
HYDRA_KEYS = ("defaults", "hydra")


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` stands for is a loopback one ('' and 0.0.0.0 are not)."""
    if not host:
        return False
    try:
        infos = socket.getaddrinfo(host, None)
    except socket.gaierror as exc:
        raise ValueError(f"host {host!r} does not resolve: {exc}") from None
    return all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


@dataclass(frozen=True)
class ServerConfig:
    """The settings of one policy server (defaults: those of conf/serve_policy.yaml).

    ``port=0`` binds an ephemeral port. ``control_hz=None`` is the checkpoint's task rate
    (10 Hz for a policy given directly); ``num_inference_steps=None`` the policy's own.
    ``seed`` makes every session's samples reproducible (reseeded at ``reset``). The
    deadlines are those of :mod:`.connection`; ``idle_timeout_s=None`` never closes an idle
    connection. ``obs_range_margin=None`` stops counting observations beyond the
    normalizer's range. ``secret`` (str or bytes, at least 16 bytes) is kept as bytes.
    """

    host: str = "127.0.0.1"
    port: int = 5555
    control_hz: float | None = None
    num_inference_steps: int | None = None
    seed: int | None = None
    secret: bytes | None = field(default=None, repr=False)
    insecure: bool = False
    auth_timeout_s: float = 5.0
    handshake_timeout_s: float = 5.0
    frame_timeout_s: float = 30.0
    idle_timeout_s: float | None = 60.0
    obs_range_margin: float | None = 1.0
    max_frame_bytes: int = wire.DEFAULT_MAX_FRAME_BYTES
    max_header_bytes: int = wire.DEFAULT_MAX_HEADER_BYTES
    session_ttl_s: float = 300.0
    max_sessions: int = 64
    max_connections: int = 16

    def __post_init__(self) -> None:
        checked = {
            "host": _string("host", self.host),
            "port": _integer("port", self.port, 0, MAX_PORT),
            "control_hz": _number("control_hz", self.control_hz, above=0, optional=True),
            "num_inference_steps": _integer(  # its range is the policy's: checked by the server
                "num_inference_steps", self.num_inference_steps, None, optional=True
            ),
            "seed": _integer("seed", self.seed, 0, MAX_SEED, optional=True),
            "secret": None if self.secret is None else frame_auth.check_secret(self.secret),
            "insecure": _boolean("insecure", self.insecure),
            "obs_range_margin": _number(
                "obs_range_margin", self.obs_range_margin, at_least=0, optional=True
            ),
            "idle_timeout_s": _number("idle_timeout_s", self.idle_timeout_s, above=0,
                                      optional=True),
            "session_ttl_s": _number("session_ttl_s", self.session_ttl_s, at_least=0),
        }
        for name in ("auth_timeout_s", "handshake_timeout_s", "frame_timeout_s"):
            checked[name] = _number(name, getattr(self, name), above=0)
        for name in ("max_frame_bytes", "max_header_bytes", "max_sessions", "max_connections"):
            checked[name] = _integer(name, getattr(self, name), 1)
        for name, value in checked.items():
            object.__setattr__(self, name, value)
        if self.secret is None and not self.insecure and not is_loopback(self.host):
            raise ValueError(
                f"host={self.host!r} is not a loopback address: anyone who reaches the port could "
                "command the robot. Give a shared secret (secret=..., or the "
                "DIFFPOUR_POLICY_SECRET environment variable for serve_policy), or, on a "
                "network you trust, insecure=true"
            )

    @classmethod
    def setting_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True)
class ServePolicyConfig:
    """The serve_policy command's settings: the checkpoint to serve and the server's."""

    checkpoint: str
    server: ServerConfig = field(default_factory=ServerConfig)
    device: str = "auto"
    use_ema: bool = True

    @classmethod
    def from_node(cls, node: Mapping) -> ServePolicyConfig:
        """From the conf/serve_policy.yaml node (a dict or an OmegaConf node)."""
        keys = [key for key in node if key not in HYDRA_KEYS]
        if isinstance(node, DictConfig):  # resolve the settings alone, not Hydra's own node
            values = OmegaConf.to_container(OmegaConf.masked_copy(node, keys), resolve=True)
        else:
            values = {key: node[key] for key in keys}
        known = (*SOURCE_KEYS, *ServerConfig.setting_names())
        unknown = sorted(str(key) for key in values if key not in known)
        if unknown:
            raise ValueError(
                f"unknown key(s) {unknown} in the serve_policy config; expected one of "
                + ", ".join(known)
            )
        checkpoint = values.pop("checkpoint", "???")
        if checkpoint == "???" or checkpoint is None:
            raise ValueError("checkpoint: missing; give checkpoint=PATH on the command line")
        values["secret"] = read_secret(values)
        source = {key: values.pop(key) for key in ("device", "use_ema") if key in values}
        values.pop("secret_file", None)
        return cls(
            checkpoint=str(checkpoint),
            server=ServerConfig(**values),
            device=_string("device", source.get("device", "auto")),
            use_ema=_boolean("use_ema", source.get("use_ema", True)),
        )


def read_secret(node: Mapping) -> str | None:
    """The shared secret: ``secret`` (the environment variable) or the file ``secret_file``."""
    secret, secret_file = node.get("secret"), node.get("secret_file")
    if secret is not None and secret_file is not None:
        raise ValueError("give the secret once: DIFFPOUR_POLICY_SECRET or secret_file, not both")
    if secret_file is None:
        return None if secret is None else str(secret)
    path = Path(secret_file)
    try:
        return path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ValueError(f"cannot read secret_file={path}: {exc}") from None


# ---------------------------------------------------------------------- checks
def _string(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, found {value!r}")
    return value


def _boolean(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, found {value!r}")
    return value


def _integer(
    name: str, value: Any, low: int | None = 0, high: int | None = None, optional: bool = False
) -> int | None:
    """``value`` as an int in [low, high] (None: unbounded), or None when ``optional``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer{' or None' if optional else ''}, "
                         f"found {value!r}")
    value = int(value)
    if high is not None and not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], found {value}")
    if high is None and low is not None and value < low:
        raise ValueError(f"{name} must be >= {low}, found {value}")
    return value


def _number(
    name: str, value: Any, above: float | None = None, at_least: float | None = None,
    optional: bool = False,
) -> float | None:
    if value is None and optional:
        return None
    none = " or None" if optional else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number{none}, found {value!r}")
    if above is not None and not value > above:
        raise ValueError(f"{name} must be > {above:g}{none}, found {value!r}")
    if at_least is not None and not value >= at_least:
        raise ValueError(f"{name} must be >= {at_least:g}{none}, found {value!r}")
    return float(value)
