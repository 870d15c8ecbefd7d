"""Serve a checkpoint's policy: ``python -m diffpour.real_world.serve_policy checkpoint=PATH``.

Options (conf/serve_policy.yaml, checked by
:class:`~diffpour.real_world.serving.config.ServePolicyConfig`): ``host`` (127.0.0.1),
``port`` (5555; 0 picks a free one), ``device``, ``use_ema``, ``num_inference_steps``,
``seed``, ``control_hz``, the shared secret (the ``DIFFPOUR_POLICY_SECRET`` environment
variable or ``secret_file``; any host but loopback needs one unless ``insecure=true``), the
deadlines and the frame / session limits. A wrong key or value stops it with one line naming
the key. Prints ``policy server listening on HOST:PORT`` once it accepts connections; Ctrl-C
or SIGTERM stops it after the requests in progress.
"""

import logging
import signal

import hydra
from omegaconf import DictConfig

from diffpour.common.checkpoint import CheckpointError
from diffpour.real_world.serving.config import ServePolicyConfig
from diffpour.real_world.serving.server import PolicyServer
from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)

log = logging.getLogger(__name__)


def make_server(cfg: DictConfig) -> PolicyServer:
    """The server of the serve_policy config ``cfg`` (built, not started)."""
    settings = ServePolicyConfig.from_node(cfg)
    return PolicyServer.from_checkpoint(
        settings.checkpoint, settings.server, use_ema=settings.use_ema, device=settings.device
    )


@hydra.main(version_base="1.3", config_path="../../conf", config_name="serve_policy")
def main(cfg: DictConfig) -> None:
    try:
        server = make_server(cfg)
    except (ValueError, CheckpointError) as exc:  # one line naming what was wrong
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
