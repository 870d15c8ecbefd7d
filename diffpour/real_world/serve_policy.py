"""Serve a checkpoint's policy: ``python -m diffpour.real_world.serve_policy checkpoint=PATH``.

Options (conf/serve_policy.yaml): ``host`` (127.0.0.1), ``port`` (5555; 0 picks a free
one), ``device``, ``use_ema``, ``num_inference_steps``, ``seed``, ``control_hz`` and the
frame / session limits. Prints ``policy server listening on HOST:PORT`` once it accepts
connections; Ctrl-C or SIGTERM stops it after the requests in progress.
"""

import logging
import signal

import hydra
from omegaconf import DictConfig

from diffpour.real_world.policy_server import PolicyServer
from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)

log = logging.getLogger(__name__)


@hydra.main(version_base="1.3", config_path="../../conf", config_name="serve_policy")
def main(cfg: DictConfig) -> None:
    server = PolicyServer.from_checkpoint(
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
    )
    signal.signal(signal.SIGTERM, lambda *_: server.request_stop())
    host, port = server.start()
    info = server.describe()
    print(
        f"policy server listening on {host}:{port} ({server.name}, n_obs_steps="
        f"{info['n_obs_steps']}, n_action_steps={info['n_action_steps']}, "
        f"control {info['control_hz']} Hz, device {info['device']})",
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
