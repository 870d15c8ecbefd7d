"""Serve a checkpoint's policy: ``python -m diffpour.real_world.serve_policy checkpoint=PATH``.

Options (conf/serve_policy.yaml): ``host`` (127.0.0.1), ``port`` (5555; 0 picks a free
one), ``device``, ``use_ema``, ``num_inference_steps``, ``seed``, ``control_hz``, the shared
secret (the ``DIFFPOUR_POLICY_SECRET`` environment variable or ``secret_file``; any host but
loopback needs one unless ``insecure=true``) and the frame / session limits. Prints ``policy
server listening on HOST:PORT`` once it accepts connections; Ctrl-C or SIGTERM stops it after
the requests in progress.
"""

import logging
import signal
from pathlib import Path

import hydra
from omegaconf import DictConfig

from diffpour.real_world.policy_server import PolicyServer
from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)

log = logging.getLogger(__name__)


def read_secret(cfg: DictConfig) -> str | None:
    """The shared secret: ``secret`` (the environment variable) or the file ``secret_file``."""
    if cfg.secret is not None and cfg.secret_file is not None:
        raise ValueError("give the secret once: DIFFPOUR_POLICY_SECRET or secret_file, not both")
    if cfg.secret_file is None:
        return None if cfg.secret is None else str(cfg.secret)
    path = Path(cfg.secret_file)
    try:
        return path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ValueError(f"cannot read secret_file={path}: {exc}") from None


def make_server(cfg: DictConfig) -> PolicyServer:
    return PolicyServer.from_checkpoint(
        cfg.checkpoint,
        use_ema=cfg.use_ema,
        device=cfg.device,
        control_hz=cfg.control_hz,
        host=cfg.host,
        port=cfg.port,
        num_inference_steps=cfg.num_inference_steps,
        seed=cfg.seed,
        max_frame_bytes=cfg.max_frame_bytes,
        frame_timeout_s=cfg.frame_timeout_s,
        session_ttl_s=cfg.session_ttl_s,
        max_sessions=cfg.max_sessions,
        max_connections=cfg.max_connections,
        secret=read_secret(cfg),
        insecure=cfg.insecure,
        auth_timeout_s=cfg.auth_timeout_s,
        obs_range_margin=cfg.obs_range_margin,
    )


@hydra.main(version_base="1.3", config_path="../../conf", config_name="serve_policy")
def main(cfg: DictConfig) -> None:
    try:
        server = make_server(cfg)
    except ValueError as exc:  # a refused setting: one line naming it, no traceback
        raise SystemExit(f"serve_policy: {exc}") from None
    signal.signal(signal.SIGTERM, lambda *_: server.request_stop())
    host, port = server.start()
    info = server.describe()
    print(
        f"policy server listening on {host}:{port} ({server.name}, n_obs_steps="
        f"{info['n_obs_steps']}, n_action_steps={info['n_action_steps']}, "
        f"control {info['control_hz']} Hz, device {info['device']}, "
        f"{'shared secret' if info['authenticated'] else 'no secret'})",
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.shutdown()
        log.info("policy server stopped")
        print("policy server stopped", flush=True)


if __name__ == "__main__":
    main()
