"""Round-trip latency of PolicyClient.act() over loopback, split into its parts.

The robot side sends three 240x320 RGB frames (uint8, the camera layout) plus joint state
and joint torque each control step; the server keeps the history, runs the policy and
returns the action chunk. Reported (median / p90 over ``--iters`` calls, after warm-up):

  round trip     act() call to return, measured by the client
  inference      predict_action + copy of the chunk to the host (server)
  preprocess     history -> policy tensors (uint8 HWC -> float CHW, to device) (server)
  transport      round trip - server time: framing, (de)serialisation, loopback TCP

The policy comes from the training config (``conf/``, variant multi_view_torque) with a
small UNet and the image encoder resizing frames to ``--resize`` (so CPU runs stay short);
``--thesis`` uses the thesis network instead (UNet 256-512-1024, full-size ResNet input).

    python benchmarks/bench_serve.py [--iters 30] [--num-inference-steps 16] [--device auto]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch
import tqdm
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffpour.real_world import wire
from diffpour.real_world.policy_client import PolicyClient
from diffpour.real_world.policy_server import PolicyServer
from diffpour.workspace.config_util import apply_obs_variant, resolve_device
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import build_policy

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
CAMERAS = ("camera_0", "camera_1", "camera_2")
H, W = 240, 320


def make_policy(args) -> tuple[torch.nn.Module, dict]:
    overrides = ["obs=multi_view_torque", f"policy.num_inference_steps={args.num_inference_steps}"]
    if not args.thesis:
        rh, rw = args.resize
        overrides += [
            f"policy.obs_encoder.resize_shape=[{rh},{rw}]",
            f"crop_shape=[{int(rh * 0.9)},{int(rw * 0.9)}]",
            "policy.down_dims=[64,128,256]",
        ]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train_diffusion_unet_hybrid", overrides=overrides)
    apply_obs_variant(cfg)
    torch.manual_seed(0)
    policy = build_policy(cfg)
    # A normaliser as fitted on data: joint ranges and torques of the right magnitude.
    rng = np.random.default_rng(0)
    normalizer = LinearNormalizer().fit(
        {
            "robot_state": torch.from_numpy(rng.uniform(-2, 2, (256, 16)).astype(np.float32)),
            "joint_torque": torch.from_numpy(rng.normal(0, 10, (256, 14)).astype(np.float32)),
            "action": torch.from_numpy(rng.uniform(-2, 2, (256, 16)).astype(np.float32)),
        }
    )
    for key in CAMERAS:
        normalizer[key] = SingleFieldLinearNormalizer.create_identity()
    policy.set_normalizer(normalizer)
    device = resolve_device(args.device)
    if device.type != "cpu":
        policy = policy.to(device)
    return policy.eval(), OmegaConf.to_container(cfg.shape_meta, resolve=True)


def observation(rng: np.random.Generator) -> dict[str, np.ndarray]:
    obs = {key: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for key in CAMERAS}
    obs["robot_state"] = rng.uniform(-1, 1, 16).astype(np.float32)
    obs["joint_torque"] = rng.normal(0, 5, 14).astype(np.float32)
    return obs


def stats(values: list[float]) -> tuple[float, float]:
    return float(np.median(values)), float(np.percentile(values, 90))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--num-inference-steps", type=int, default=16)
    parser.add_argument("--resize", type=int, nargs=2, default=(96, 128), metavar=("H", "W"))
    parser.add_argument("--thesis", action="store_true", help="the thesis-size network")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    policy, shape_meta = make_policy(args)
    n_params = sum(p.numel() for p in policy.parameters())
    rng = np.random.default_rng(1)
    frames = [observation(rng) for _ in range(8)]
    frame_bytes = sum(len(b) for b in wire.encode_message("act", arrays=frames[0]))

    parts = {"round_trip": [], "inference": [], "preprocess": [], "transport": []}
    with PolicyServer(policy, shape_meta, port=0) as server:
        with PolicyClient(*server.address, timeout=120.0) as client:
            info = client.hello()
            for i in tqdm.trange(args.warmup + args.iters, desc="act() round trips"):
                obs = dict(frames[i % len(frames)], timestamp=np.float64(i * 0.1))
                actions, reply = client.act(obs, seed=i)
                if i < args.warmup:
                    continue
                parts["round_trip"].append(reply["round_trip_ms"])
                parts["inference"].append(reply["inference_ms"])
                parts["preprocess"].append(reply["preprocess_ms"])
                parts["transport"].append(reply["round_trip_ms"] - reply["server_ms"])
    assert actions.shape == (info["n_action_steps"], 16)

    device = str(info["device"])
    if device.startswith("cuda"):
        device += f" ({torch.cuda.get_device_name()})"
    result = {
        "device": device,
        "cpu": platform.processor() or platform.machine(),
        "torch_threads": torch.get_num_threads(),
        "policy_parameters_M": round(n_params / 1e6, 2),
        "network": "thesis" if args.thesis else f"small (resize {args.resize[0]}x{args.resize[1]})",
        "num_inference_steps": args.num_inference_steps,
        "request_frame_bytes": frame_bytes,
        "iters": args.iters,
        "ms": {name: dict(zip(("median", "p90"), stats(v), strict=True))
               for name, v in parts.items()},
    }
    print(
        f"\nact() over loopback: 3 x {H}x{W} RGB + robot_state(16) + joint_torque(14), "
        f"request {frame_bytes / 1e6:.2f} MB, reply {info['n_action_steps']}x16 float32"
    )
    print(
        f"policy: {result['network']}, {result['policy_parameters_M']} M parameters, "
        f"{args.num_inference_steps} denoising steps, device {device}, "
        f"{result['torch_threads']} torch threads, {args.iters} calls"
    )
    print(f"{'part':<12} {'median ms':>10} {'p90 ms':>10}")
    for name, values in result["ms"].items():
        print(f"{name:<12} {values['median']:>10.2f} {values['p90']:>10.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
