"""Round-trip latency of PolicyClient.act() over loopback, split into its parts.

The robot side sends three 240x320 RGB frames (uint8, the camera layout) plus joint state
and joint torque each control step; the server keeps the history, runs the policy and
returns the action chunk. Reported (median / p90 over ``--iters`` calls, after warm-up):

  round trip     act() call to return, measured by the client
  inference      predict_action + copy of the chunk to the host (server)
  preprocess     history -> policy tensors (uint8 HWC -> float CHW, to device) (server)
  transport      round trip - server time: framing, (de)serialisation, loopback TCP

``--auth`` repeats the round trips on a server with a shared secret (handshake, HMAC-SHA256
tag on every frame both ways) and times tagging and checking one request frame alone.
``--load`` runs ``--good`` well-behaved clients concurrently, first alone, then beside
``--bad-threads`` threads opening misbehaving connections (random bytes, HTTP requests, huge
length prefixes, bad JSON, truncated frames, port scans, wrong secrets) for as long as the good
clients run; it reports the good clients' round trips both times and the bad connections the
server handled per second. The load runs on a server with a shared secret.

``--clients N [N ...]`` runs only a paced load instead: N clients side by side, each sending
one observation at every tick of ``--hz`` (10) for ``--duration`` seconds (ticks staggered
across the clients; a client still waiting for its reply skips the ticks that pass), against
one server. Per N it reports the replies' latency p50 / p95 / p99, the replies later than the
action window (``--window``, default n_action_steps / control_hz = 0.6 s), the requests
dropped (no reply within ``--timeout``, or an error) and the ticks skipped. ``--sweep`` raises
N (1, 2, 4 ... then bisected, up to ``--max-clients``) to the fewest clients whose p99 exceeds
the window. The clients are threads of this process, beside the server.

The policy comes from the training config (``conf/``, variant multi_view_torque) with a
small UNet and the image encoder resizing frames to ``--resize`` (so CPU runs stay short);
``--thesis`` uses the thesis network instead (UNet 256-512-1024, full-size ResNet input).

    python benchmarks/bench_serve.py [--iters 30] [--num-inference-steps 16] [--device auto]
                                     [--auth] [--load [--good 2] [--bad-threads 8]]
    python benchmarks/bench_serve.py --clients 1 2 4 [--duration 10] [--hz 10]
    python benchmarks/bench_serve.py --sweep [--max-clients 64]
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import tqdm
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffpour.policy.loading import build_policy
from diffpour.real_world.serving import frame_auth, wire
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.fault_clients import BAD_KINDS, bad_client
from diffpour.real_world.serving.policy_client import (
    PolicyClient,
    PolicyConnectionError,
    PolicyServerError,
)
from diffpour.real_world.serving.server import PolicyServer
from diffpour.workspace.config_util import resolve_device

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
CAMERAS = ("camera_0", "camera_1", "camera_2")
H, W = 240, 320
SECRET = "benchmark secret, not for a robot"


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


def summary(values: list[float], percents=(50, 90)) -> dict[str, float]:
    """Percentiles of ``values`` by name: median, p90, p95, p99 ... (NaN when empty)."""
    if not len(values):
        return {("median" if q == 50 else f"p{q}"): float("nan") for q in percents}
    return {("median" if q == 50 else f"p{q}"): float(np.percentile(values, q)) for q in percents}


def round_trips(address, frames, iters: int, warmup: int, secret=None, desc=None, seed=0):
    """Per part, the ms of ``iters`` act() calls of one client (after ``warmup`` calls)."""
    parts = {"round_trip": [], "inference": [], "preprocess": [], "transport": []}
    with PolicyClient(*address, timeout=120.0, secret=secret) as client:
        info = client.hello()
        steps = range(warmup + iters)
        for i in tqdm.tqdm(steps, desc=desc, leave=False) if desc else steps:
            obs = dict(frames[(seed + i) % len(frames)], timestamp=np.float64(i * 0.1))
            actions, reply = client.act(obs, seed=i)
            if i < warmup:
                continue
            parts["round_trip"].append(reply["round_trip_ms"])
            parts["inference"].append(reply["inference_ms"])
            parts["preprocess"].append(reply["preprocess_ms"])
            parts["transport"].append(reply["round_trip_ms"] - reply["server_ms"])
    assert actions.shape == (info["n_action_steps"], 16)
    return parts, info


def tag_cost_ms(frame: dict[str, np.ndarray], repeats: int = 20) -> float:
    """Tagging one request frame on one side and checking it on the other, in ms."""
    nonce = frame_auth.new_nonce()
    sender = frame_auth.FrameAuth(SECRET.encode(), nonce, nonce, side="client")
    receiver = frame_auth.FrameAuth(SECRET.encode(), nonce, nonce, side="server")
    buffers = wire.encode_message("act", arrays=frame)
    began = time.perf_counter()
    for _ in range(repeats):
        assert receiver.verify(buffers, sender.sign(buffers))
    return (time.perf_counter() - began) * 1e3 / repeats


def good_clients(address, frames, args, bad_threads: int) -> dict:
    """``args.good`` clients' round trips, beside ``bad_threads`` misbehaving ones."""
    done = threading.Event()
    handled = []

    def attack(i: int) -> None:
        rng = np.random.default_rng(i)
        k = 0
        while not done.is_set():
            bad_client(address, BAD_KINDS[(i + k) % len(BAD_KINDS)], rng, quiet_s=0.2)
            handled.append(1)
            k += 1

    began = time.perf_counter()
    with ThreadPoolExecutor(max(1, bad_threads)) as bad_pool:
        attacks = [bad_pool.submit(attack, i) for i in range(bad_threads)]
        with ThreadPoolExecutor(args.good) as pool:
            runs = [pool.submit(round_trips, address, frames, args.iters, args.warmup,
                                SECRET, None, 3 * g) for g in range(args.good)]
            trips = [ms for run in runs for ms in run.result()[0]["round_trip"]]
        done.set()
        for attack_run in attacks:
            attack_run.result()
    seconds = time.perf_counter() - began
    return {"round_trip_ms": summary(trips), "bad_connections": len(handled),
            "bad_connections_per_s": len(handled) / seconds}


def paced_client(address, frames, index: int, n_clients: int, args, ready) -> dict:
    """One robot: an act() call at every tick of ``args.hz`` for ``args.duration`` s (ticks
    staggered across the clients), never two at once; what happened to each request.
    ``ready``: a barrier of all clients that returns the common start time."""
    period = 1.0 / args.hz
    out = {"latency_s": [], "late": 0, "dropped": 0, "skipped_ticks": 0, "errors": Counter()}
    client = PolicyClient(*address, timeout=args.timeout, secret=None)
    client.hello()
    client.act(frames[index % len(frames)])  # warm: connection and session ready
    began = ready()
    start = began + index * period / n_clients
    tick = 0
    while True:
        due = start + tick * period
        if due - began >= args.duration:
            break
        time.sleep(max(0.0, due - time.perf_counter()))
        sent = time.perf_counter()
        obs = dict(frames[(index + tick) % len(frames)], timestamp=np.float64(due))
        try:
            client.act(obs)
            latency = time.perf_counter() - sent
            out["latency_s"].append(latency)
            out["late"] += latency > args.window
        except (PolicyConnectionError, PolicyServerError) as exc:
            out["dropped"] += 1
            out["errors"][getattr(exc, "code", type(exc).__name__)] += 1
        # The next tick that has not passed yet: ticks missed while waiting are skipped.
        next_tick = max(tick + 1, int(np.ceil((time.perf_counter() - start) / period)))
        out["skipped_ticks"] += next_tick - tick - 1
        tick = next_tick
    client.close()
    return out


def paced_load(address, frames, n_clients: int, args) -> dict:
    """``n_clients`` robots at ``args.hz`` side by side for ``args.duration`` seconds."""
    began = []
    barrier = threading.Barrier(n_clients, action=lambda: began.append(time.perf_counter()))

    def ready() -> float:  # once every client has connected and warmed up
        barrier.wait(timeout=600)
        return began[0]

    with ThreadPoolExecutor(n_clients) as pool:
        runs = [pool.submit(paced_client, address, frames, i, n_clients, args, ready)
                for i in range(n_clients)]
        results = [run.result() for run in runs]
    latency = [v for r in results for v in r["latency_s"]]
    errors = sum((r["errors"] for r in results), Counter())
    return {
        "clients": n_clients,
        "replies": len(latency),
        "latency_s": summary(latency, (50, 95, 99)),
        "late": sum(r["late"] for r in results),
        "dropped": sum(r["dropped"] for r in results),
        "skipped_ticks": sum(r["skipped_ticks"] for r in results),
        "errors": dict(errors),
    }


def client_counts(args, run) -> tuple[list[dict], int | None]:
    """The paced load at each of ``args.clients``, or (``--sweep``) at 1, 2, 4 ... clients
    until p99 exceeds the window, then bisected: (the runs, the fewest clients whose p99
    exceeded the window, None if none did)."""
    runs = {}

    def over(n: int) -> bool:
        if n not in runs:
            runs[n] = run(n)
            print_load_row(runs[n], args.window)
        return not runs[n]["latency_s"]["p99"] <= args.window  # NaN (no reply) is over

    if not args.sweep:
        counts = [n for n in args.clients if over(n)]
        return [runs[n] for n in args.clients], min(counts, default=None)
    n, fine = 1, 0
    while not over(n):
        fine = n
        if n >= args.max_clients:
            return [runs[k] for k in sorted(runs)], None
        n = min(2 * n, args.max_clients)
    while n - fine > 1:  # p99 <= window at fine clients, above at n: bisect
        mid = (fine + n) // 2
        fine, n = (fine, mid) if over(mid) else (mid, n)
    return [runs[k] for k in sorted(runs)], n


def print_load_row(row: dict, window: float) -> None:
    ms = {k: v * 1e3 for k, v in row["latency_s"].items()}
    flag = "  p99 > window" if not row["latency_s"]["p99"] <= window else ""
    print(f"{row['clients']:>7} {row['replies']:>8} {ms['median']:>8.0f} {ms['p95']:>8.0f} "
          f"{ms['p99']:>8.0f} {row['late']:>6} {row['dropped']:>8} {row['skipped_ticks']:>8}"
          f"{flag}", flush=True)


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
    parser.add_argument("--auth", action="store_true", help="also with a shared secret")
    parser.add_argument("--load", action="store_true", help="good clients beside bad ones")
    parser.add_argument("--good", type=int, default=2, help="good clients in --load")
    parser.add_argument("--bad-threads", type=int, default=8, help="bad-client threads (--load)")
    parser.add_argument("--clients", type=int, nargs="+", default=None, metavar="N",
                        help="only the paced load: N clients at --hz for --duration s, per N")
    parser.add_argument("--sweep", action="store_true",
                        help="only the paced load, raising N until p99 exceeds --window")
    parser.add_argument("--max-clients", type=int, default=64, help="where --sweep stops")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per N")
    parser.add_argument("--hz", type=float, default=10.0, help="requests per client per s")
    parser.add_argument("--window", type=float, default=None,
                        help="action window, s (default n_action_steps / control_hz: 0.6)")
    parser.add_argument("--timeout", type=float, default=5.0,
                        help="client timeout, s: a reply later than this is dropped")
    args = parser.parse_args(argv)
    if args.clients is not None and (args.sweep or min(args.clients) < 1):
        parser.error("--clients takes counts >= 1, and not with --sweep")
    if args.threads:
        torch.set_num_threads(args.threads)

    policy, shape_meta = make_policy(args)
    n_params = sum(p.numel() for p in policy.parameters())
    rng = np.random.default_rng(1)
    frames = [observation(rng) for _ in range(8)]
    frame_bytes = sum(len(b) for b in wire.encode_message("act", arrays=frames[0]))

    if args.clients is not None or args.sweep:
        return paced(policy, shape_meta, frames, frame_bytes, args)
    with PolicyServer(policy, shape_meta, ServerConfig(port=0)) as server:
        parts, info = round_trips(server.address, frames, args.iters, args.warmup,
                                  desc="act() round trips")
    extra = {}
    if args.auth:
        with PolicyServer(policy, shape_meta, ServerConfig(port=0, secret=SECRET)) as server:
            tagged, _ = round_trips(server.address, frames, args.iters, args.warmup, SECRET,
                                    desc="act() round trips, shared secret")
        extra["auth"] = {"round_trip_ms": summary(tagged["round_trip"]),
                         "transport_ms": summary(tagged["transport"]),
                         "tag_and_check_request_ms": tag_cost_ms(frames[0])}
    if args.load:
        # One warning per refused connection: thousands here.
        logging.getLogger("diffpour.real_world.serving").setLevel(logging.ERROR)
        config = ServerConfig(port=0, secret=SECRET, max_connections=64, auth_timeout_s=2.0)
        with PolicyServer(policy, shape_meta, config) as server:
            quiet = good_clients(server.address, frames, args, bad_threads=0)
            loaded = good_clients(server.address, frames, args, bad_threads=args.bad_threads)
            alive = server.connections.accepting and not server.stopped
        extra["load"] = {"good_clients": args.good, "bad_threads": args.bad_threads,
                         "quiet": quiet, "under_attack": loaded, "server_up": alive}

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
        "ms": {name: summary(v) for name, v in parts.items()},
        **extra,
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
    if "auth" in result:
        auth = result["auth"]
        print(f"with a shared secret: round trip {auth['round_trip_ms']['median']:.2f} ms median "
              f"(p90 {auth['round_trip_ms']['p90']:.2f}), transport "
              f"{auth['transport_ms']['median']:.2f} ms; tagging + checking one request frame "
              f"{auth['tag_and_check_request_ms']:.2f} ms")
    if "load" in result:
        load = result["load"]
        for name in ("quiet", "under_attack"):
            run = load[name]
            print(f"{load['good_clients']} good clients, {name.replace('_', ' ')}: round trip "
                  f"{run['round_trip_ms']['median']:.2f} ms median (p90 "
                  f"{run['round_trip_ms']['p90']:.2f}); bad connections handled: "
                  f"{run['bad_connections']} ({run['bad_connections_per_s']:.0f}/s)")
        print(f"server still up: {load['server_up']}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


def paced(policy, shape_meta, frames, frame_bytes: int, args) -> dict:
    """The paced load (--clients / --sweep) on one server of ``policy``."""
    most = args.max_clients if args.sweep else max(args.clients)
    config = ServerConfig(port=0, max_connections=most + 4, max_sessions=most + 4)
    with PolicyServer(policy, shape_meta, config) as server:
        info = server.describe()
        if args.window is None:
            args.window = info["n_action_steps"] / info["control_hz"]
        device = info["device"]
        if device.startswith("cuda"):
            device += f" ({torch.cuda.get_device_name()})"
        print(f"paced load: each client sends one observation (3 x {H}x{W} RGB, "
              f"{frame_bytes / 1e6:.2f} MB) every {1 / args.hz:.2f} s for {args.duration:g} s; "
              f"window {args.window:g} s, timeout {args.timeout:g} s; policy "
              f"{'thesis' if args.thesis else 'small'}, {args.num_inference_steps} denoising "
              f"steps, device {device}, {torch.get_num_threads()} torch threads")
        print(f"{'clients':>7} {'replies':>8} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} "
              f"{'late':>6} {'dropped':>8} {'skipped':>8}")
        runs, first_over = client_counts(
            args, lambda n: paced_load(server.address, frames, n, args))
    if first_over is None:
        print(f"p99 stayed within the {args.window:g} s window up to "
              f"{max(r['clients'] for r in runs)} clients")
    else:
        print(f"p99 exceeds the {args.window:g} s window from {first_over} client(s) on")
    result = {"device": device, "cpu": platform.processor() or platform.machine(),
              "torch_threads": torch.get_num_threads(), "hz": args.hz,
              "duration_s": args.duration, "window_s": args.window, "timeout_s": args.timeout,
              "num_inference_steps": args.num_inference_steps, "request_frame_bytes": frame_bytes,
              "runs": runs, "first_clients_over_window": first_over}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
