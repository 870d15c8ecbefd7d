"""Batch-1 inference latency of the thesis policy for its three observation variants.

For each variant (single view; three views; three views + joint torque) and scheduler
(DDPM 100 steps, DDIM 10 steps) it reports the median, p90 and p99 of ``predict_action``
(one action chunk) over ``--repeats`` runs after warm-up, split into encoder and denoising
time, the UNet alone per denoising step (with and without the cached global-condition
projection) and the process' peak memory. Each variant runs in its own process so the
memory figures do not mix.

``--device cuda`` runs on the GPU (``auto``, the default: CUDA when available).
``--compile`` compiles the UNet with ``torch.compile(mode="reduce-overhead")``, which on
CUDA replays each denoising step as a CUDA graph (the first calls compile; warm-up is at
least 3 runs). ``--bf16`` adds a separately reported DDIM run with the UNet weights in
bfloat16 and the image encoders under bfloat16 autocast (channels-last), with the largest
deviation of its actions from the float32 ones for the same seed, relative to the action
scale (bf16 is worth it where that stays within 1 %). ``--channels-last`` stores the float32
image encoders channels-last. ``--frame-cache`` adds DDIM calls of a policy with
``cache_frames=True`` on a stream that brings one new frame per call (as the policy server
sees a robot): its encoder time against encoding all ``n_obs_steps`` frames, and the largest
difference of its actions from full encoding.

    python benchmarks/bench_inference.py --quick            # ~10 runs each
    python benchmarks/bench_inference.py --bf16 --json out.json
    python benchmarks/bench_inference.py --device cuda --compile --bf16 --frame-cache
    python benchmarks/bench_inference.py --quick --variants multi_view_torque \
        --schedulers ddim10 --frame-cache --unet-repeats 5     # the frame cache on a CPU
"""

from __future__ import annotations

import argparse
import copy
import json
import resource
import statistics
import subprocess
import sys
import time

import torch
import tqdm
from diffusers import DDIMScheduler, DDPMScheduler

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder
from diffpour.model.vision.resnet import get_resnet
from diffpour.policy.diffusion_unet_hybrid_image_policy import DiffusionUnetHybridImagePolicy

BANDWIDTH_BOUND_MS = 29.0  # DESIGN.md: the original UNet's fp32 batch-1 step on this machine
VARIANTS = {
    "single_view": (("camera_0",), False),
    "multi_view": (("camera_0", "camera_1", "camera_2"), False),
    "multi_view_torque": (("camera_0", "camera_1", "camera_2"), True),
}
SCHEDULERS = {"ddpm100": (DDPMScheduler, 100), "ddim10": (DDIMScheduler, 10)}


def shape_meta(variant: str) -> dict:
    cameras, torque = VARIANTS[variant]
    obs = {cam: {"shape": [3, 240, 320], "type": "rgb"} for cam in cameras}
    obs["robot_state"] = {"shape": [16], "type": "low_dim"}
    if torque:
        obs["joint_torque"] = {"shape": [14], "type": "low_dim"}
    return {"obs": obs, "action": {"shape": [16]}}


def build_policy(
    variant: str, scheduler_name: str, cache_frames: bool = False
) -> DiffusionUnetHybridImagePolicy:
    """The thesis configuration (Appendix A + the original real-robot encoder settings)."""
    meta = shape_meta(variant)
    cls, _ = SCHEDULERS[scheduler_name]
    scheduler = cls(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon",
        clip_sample=True,
    )
    encoder = MultiImageObsEncoder(
        meta, get_resnet("resnet18", norm="group"), crop_shape=(216, 288), random_crop=True
    )
    policy = DiffusionUnetHybridImagePolicy(
        meta, scheduler, encoder, horizon=8, n_action_steps=6, n_obs_steps=3,
        cache_frames=cache_frames,
    )
    g = torch.Generator().manual_seed(0)
    normalizer = LinearNormalizer()
    stats = {
        k: torch.randn(256, *m["shape"], generator=g)
        for k, m in meta["obs"].items()
        if m["type"] == "low_dim"
    }
    stats["action"] = torch.randn(256, 16, generator=g)
    normalizer.fit(stats)
    for key, m in meta["obs"].items():
        if m["type"] == "rgb":
            normalizer[key] = SingleFieldLinearNormalizer.create_identity()
    policy.set_normalizer(normalizer)
    return policy.eval()


def observation(variant: str, device: torch.device, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        k: torch.rand(1, 3, *m["shape"], generator=g).to(device)
        for k, m in shape_meta(variant)["obs"].items()
    }


def frame_stream(variant: str, device: torch.device, calls: int) -> list[dict[str, torch.Tensor]]:
    """Observation histories of ``calls`` calls, each bringing one new step (all keys)."""
    steps = [{k: v[:, :1] for k, v in observation(variant, device, seed).items()}
             for seed in range(calls + 2)]
    return [{k: torch.cat([s[k] for s in steps[i : i + 3]], 1) for k in steps[0]}
            for i in range(calls)]


def _percentile(ms: list[float], q: float) -> float:
    return ms[min(len(ms) - 1, int(round(q * (len(ms) - 1))))]


def summarize(seconds: list[float]) -> dict[str, float]:
    ms = sorted(s * 1000 for s in seconds)
    # The minimum is the figure least disturbed by other work on a shared machine.
    return {"median_ms": statistics.median(ms), "p90_ms": _percentile(ms, 0.9),
            "p99_ms": _percentile(ms, 0.99), "min_ms": ms[0], "n": len(ms)}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":  # CUDA work is asynchronous: wait before reading the clock
        torch.cuda.synchronize(device)


def time_predict(policy, obs, steps, repeats, warmup, autocast=False, label="") -> dict:
    """Timing of ``predict_action``; ``obs`` is one observation or a list to cycle through."""
    stream = obs if isinstance(obs, list) else [obs]
    device_type = policy.device.type
    runs = {"total_s": [], "encoder_s": [], "denoise_s": []}
    for i in tqdm.trange(warmup + repeats, desc=label, file=sys.stderr, leave=False):
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=autocast):
            policy.predict_action(
                stream[i % len(stream)], generator=torch.Generator().manual_seed(i),
                num_inference_steps=steps,
            )
        if i >= warmup:
            for key in runs:
                runs[key].append(policy.last_timing[key])
    return {key.removesuffix("_s"): summarize(values) for key, values in runs.items()}


def time_unet_step(policy, repeats: int, warmup: int) -> dict:
    unet, device = policy.model, policy.device
    dtype = next(unet.parameters()).dtype
    sample = torch.randn(1, policy.horizon, policy.action_dim, dtype=dtype, device=device)
    cond = torch.randn(1, unet.global_cond_dim, dtype=dtype, device=device)
    step = torch.tensor(50, device=device)
    result = {}
    with torch.no_grad():
        cache = unet.prepare_condition(cond, 1)
        calls = {
            "cached_cond": lambda: unet(sample, step, cond_cache=cache),
            "plain": lambda: unet(sample, step, cond),
        }
        for name, call in calls.items():
            times = []
            for i in range(warmup + repeats):
                _sync(device)
                t0 = time.perf_counter()
                call()
                _sync(device)
                if i >= warmup:
                    times.append(time.perf_counter() - t0)
            result[name] = summarize(times)
    return result


def ddim_actions(policy, obs, autocast=False) -> torch.Tensor:
    """The actions of DDIM-10 for a fixed seed (deterministic given the initial noise)."""
    policy.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
    with torch.autocast(policy.device.type, dtype=torch.bfloat16, enabled=autocast):
        return policy.predict_action(
            obs, generator=torch.Generator().manual_seed(0), num_inference_steps=10
        )["action"].float()


def time_frame_cache(policy, variant: str, args) -> dict:
    """DDIM-10 of the policy with a frame cache on a stream of one new frame per call."""
    device = policy.device
    cached = build_policy(variant, "ddim10", cache_frames=True).to(device)
    cached.load_state_dict(policy.state_dict())
    if args.compile:
        cached.model.compile(mode="reduce-overhead")
    stream = frame_stream(variant, device, args.warmup + args.repeats)
    out = {"fp32": time_predict(cached, stream, 10, args.repeats, args.warmup,
                                label=f"{variant} frame cache ddim10")}
    check = frame_stream(variant, device, 4)
    cached.reset()
    out["max_abs_action_diff"] = max(
        (ddim_actions(cached, obs) - ddim_actions(policy, obs)).abs().max().item()
        for obs in check
    )
    return out


def worker(variant: str, args) -> dict:
    torch.manual_seed(0)
    device = torch.device(args.device)
    obs = observation(variant, device)
    out = {"variant": variant, "threads": torch.get_num_threads(), "device": str(device),
           "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "compile": args.compile, "fp32": {}, "bf16": {}}
    policy = build_policy(variant, "ddpm100").to(device)
    if args.channels_last:
        policy.obs_encoder.rgb_models.to(memory_format=torch.channels_last)
    if args.compile:
        policy.model.compile(mode="reduce-overhead")
    out["params_M"] = {
        "encoder": sum(p.numel() for p in policy.obs_encoder.parameters()) / 1e6,
        "unet": sum(p.numel() for p in policy.model.parameters()) / 1e6,
    }
    warmup = 3
    out["unet_step_fp32"] = time_unet_step(policy, args.unet_repeats, warmup)
    if args.unet_only:
        return _with_memory(out, device)
    for name in args.schedulers:
        cls, steps = SCHEDULERS[name]
        policy.noise_scheduler = cls.from_config(policy.noise_scheduler.config)
        out["fp32"][name] = time_predict(
            policy, obs, steps, args.repeats, args.warmup, label=f"{variant} fp32 {name}"
        )

    if args.bf16:
        fast = copy.deepcopy(policy)
        fast.model.to(torch.bfloat16)
        fast.obs_encoder.rgb_models.to(memory_format=torch.channels_last)
        out["unet_step_bf16"] = time_unet_step(fast, args.unet_repeats, warmup)
        # DDIM only: the bf16 path is a latency option; DDPM-100 would only scale it by 10.
        fast.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
        out["bf16"]["ddim10"] = time_predict(
            fast, obs, 10, args.repeats, args.warmup, autocast=True, label=f"{variant} bf16 ddim10"
        )
        # Accuracy of the fast path: same seed, DDIM (deterministic given the initial noise).
        ref, low = ddim_actions(policy, obs), ddim_actions(fast, obs, autocast=True)
        out["bf16_max_abs_action_diff"] = (low - ref).abs().max().item()
        out["action_scale"] = ref.abs().max().item()
    if args.frame_cache:
        out["frame_cache"] = time_frame_cache(policy, variant, args)
    return _with_memory(out, device)


def _with_memory(out: dict, device: torch.device) -> dict:
    out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device.type == "cuda":
        out["peak_cuda_MiB"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def report(results: list[dict]) -> None:
    def fmt(r):
        return f"{r['median_ms']:9.1f} {r['p99_ms']:9.1f}"

    first = results[0]
    compiled = ", UNet compiled (reduce-overhead)" if first["compile"] else ""
    print(f"\ndevice: {first['device_name']}{compiled}   threads: {first['threads']}   "
          "(median / p99 in ms, one action chunk at batch 1)")
    for res in results:
        step = res["unet_step_fp32"]["cached_cond"]["median_ms"]
        cuda = f", peak CUDA {res['peak_cuda_MiB']:.0f} MiB" if "peak_cuda_MiB" in res else ""
        print(
            f"\n== {res['variant']}  encoder {res['params_M']['encoder']:.2f} M params, "
            f"UNet {res['params_M']['unet']:.3f} M, peak RSS {res['peak_rss_MiB']:.0f} MiB{cuda}"
        )
        for precision in ("fp32", "bf16"):
            if not res[precision]:
                continue
            print(f"  {precision:5s} {'':8s} {'total':>19s} {'encoder':>19s} {'denoising':>19s}")
            for name, r in res[precision].items():
                print(
                    f"  {precision:5s} {name:8s} {fmt(r['total'])} {fmt(r['encoder'])} "
                    f"{fmt(r['denoise'])}"
                )
        cached = res["unet_step_fp32"]["cached_cond"]
        plain = res["unet_step_fp32"]["plain"]
        print(
            f"  UNet step fp32: median {step:.1f} ms (min {cached['min_ms']:.1f}) with cached "
            f"condition, median {plain['median_ms']:.1f} ms (min {plain['min_ms']:.1f}) plain; "
            f"median / {BANDWIDTH_BOUND_MS:.0f} ms = {step / BANDWIDTH_BOUND_MS:.2f}"
        )
        if res.get("unet_step_bf16"):
            bf = res["unet_step_bf16"]["cached_cond"]
            relative = res["bf16_max_abs_action_diff"] / res["action_scale"]
            print(
                f"  UNet step bf16 weights: median {bf['median_ms']:.1f} ms "
                f"(min {bf['min_ms']:.1f}); bf16 max |action diff| "
                f"{res['bf16_max_abs_action_diff']:.2e} (action scale "
                f"{res['action_scale']:.2f}: {100 * relative:.2f} %, "
                f"{'within' if relative <= 0.01 else 'beyond'} 1 %)"
            )
        if "frame_cache" in res:
            cache = res["frame_cache"]["fp32"]
            print(f"  fp32  ddim10 + frame cache (one new frame per call) {fmt(cache['total'])} "
                  f"{fmt(cache['encoder'])} {fmt(cache['denoise'])}")
            full = res["fp32"].get("ddim10")
            if full:
                ratio = full["encoder"]["median_ms"] / cache["encoder"]["median_ms"]
                print(f"  frame cache: encoder median {cache['encoder']['median_ms']:.1f} ms vs "
                      f"{full['encoder']['median_ms']:.1f} ms encoding all frames "
                      f"({ratio:.2f}x); max |action diff| "
                      f"{res['frame_cache']['max_abs_action_diff']:.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="10 runs each, 1 warm-up")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--unet-repeats", type=int, default=100)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--schedulers", nargs="+", choices=list(SCHEDULERS),
                        default=list(SCHEDULERS))
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the UNet (mode reduce-overhead: CUDA graphs)")
    parser.add_argument("--frame-cache", action="store_true",
                        help="also time a policy that encodes each new camera frame once")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--bf16", action="store_true", help="also time bf16 inference")
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--unet-only", action="store_true", help="only the UNet step timing")
    parser.add_argument("--json", default=None, help="write the results to this file")
    parser.add_argument("--worker", choices=list(VARIANTS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.quick:
        args.repeats, args.warmup, args.unet_repeats = 10, 1, min(args.unet_repeats, 30)
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit(f"--device {args.device}: CUDA is not available here")
    if args.compile:
        args.warmup = max(args.warmup, 3)  # the first calls compile and record the graphs
    if args.threads:
        torch.set_num_threads(args.threads)

    if args.worker:
        print(json.dumps(worker(args.worker, args)))
        return
    results = []
    passthrough = [a for a in sys.argv[1:] if a != "--variants" and a not in VARIANTS]
    passthrough += ["--device", args.device]  # resolved once: every worker on the same device
    for variant in args.variants:
        print(f"running {variant} ...", flush=True)
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", variant, *passthrough],
            stdout=subprocess.PIPE,  # the result; progress goes to stderr
            text=True,
        )
        if proc.returncode != 0:
            sys.exit(f"{variant} failed (exit code {proc.returncode})")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    report(results)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
