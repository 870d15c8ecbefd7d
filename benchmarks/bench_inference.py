"""Batch-1 inference latency of the thesis policy for its three observation variants.

For each variant (single view; three views; three views + joint torque) and scheduler
(DDPM 100 steps, DDIM 10 steps) it reports the median and p90 of ``predict_action`` over
``--repeats`` runs after warm-up, split into encoder and denoising time, the UNet alone
per denoising step (with and without the cached global-condition projection) and the
process' peak resident memory. Each variant runs in its own process so the memory figures
do not mix.

``--bf16`` adds a separately reported DDIM run with the UNet weights in bfloat16 and the
image encoders under bfloat16 autocast (channels-last), with the largest deviation of its
actions from the float32 ones for the same seed. ``--channels-last`` stores the float32 image
encoders channels-last.

    python benchmarks/bench_inference.py --quick            # ~10 runs each
    python benchmarks/bench_inference.py --bf16 --json out.json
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


def build_policy(variant: str, scheduler_name: str) -> DiffusionUnetHybridImagePolicy:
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
        meta, scheduler, encoder, horizon=8, n_action_steps=6, n_obs_steps=3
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


def observation(variant: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        k: torch.rand(1, 3, *m["shape"], generator=g) for k, m in shape_meta(variant)["obs"].items()
    }


def summarize(seconds: list[float]) -> dict[str, float]:
    ms = sorted(s * 1000 for s in seconds)
    p90 = ms[min(len(ms) - 1, int(round(0.9 * (len(ms) - 1))))]
    # The minimum is the figure least disturbed by other work on a shared machine.
    return {"median_ms": statistics.median(ms), "p90_ms": p90, "min_ms": ms[0], "n": len(ms)}


def time_predict(policy, obs, steps, repeats, warmup, autocast=False, label="") -> dict:
    runs = {"total_s": [], "encoder_s": [], "denoise_s": []}
    for i in tqdm.trange(warmup + repeats, desc=label, file=sys.stderr, leave=False):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            policy.predict_action(
                obs, generator=torch.Generator().manual_seed(i), num_inference_steps=steps
            )
        if i >= warmup:
            for key in runs:
                runs[key].append(policy.last_timing[key])
    return {key.removesuffix("_s"): summarize(values) for key, values in runs.items()}


def time_unet_step(policy, repeats: int, warmup: int) -> dict:
    unet = policy.model
    dtype = next(unet.parameters()).dtype
    sample = torch.randn(1, policy.horizon, policy.action_dim, dtype=dtype)
    cond = torch.randn(1, unet.global_cond_dim, dtype=dtype)
    result = {}
    with torch.no_grad():
        cache = unet.prepare_condition(cond, 1)
        calls = {
            "cached_cond": lambda: unet(sample, 50, cond_cache=cache),
            "plain": lambda: unet(sample, 50, cond),
        }
        for name, call in calls.items():
            times = []
            for i in range(warmup + repeats):
                t0 = time.perf_counter()
                call()
                if i >= warmup:
                    times.append(time.perf_counter() - t0)
            result[name] = summarize(times)
    return result


def worker(variant: str, args) -> dict:
    torch.manual_seed(0)
    obs = observation(variant)
    out = {"variant": variant, "threads": torch.get_num_threads(), "fp32": {}, "bf16": {}}
    policy = build_policy(variant, "ddpm100")
    if args.channels_last:
        policy.obs_encoder.rgb_models.to(memory_format=torch.channels_last)
    out["params_M"] = {
        "encoder": sum(p.numel() for p in policy.obs_encoder.parameters()) / 1e6,
        "unet": sum(p.numel() for p in policy.model.parameters()) / 1e6,
    }
    out["unet_step_fp32"] = time_unet_step(policy, args.unet_repeats, 3)
    if args.unet_only:
        out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return out
    for name, (cls, steps) in SCHEDULERS.items():
        policy.noise_scheduler = cls.from_config(policy.noise_scheduler.config)
        out["fp32"][name] = time_predict(
            policy, obs, steps, args.repeats, args.warmup, label=f"{variant} fp32 {name}"
        )

    if args.bf16:
        fast = copy.deepcopy(policy)
        fast.model.to(torch.bfloat16)
        fast.obs_encoder.rgb_models.to(memory_format=torch.channels_last)
        out["unet_step_bf16"] = time_unet_step(fast, args.unet_repeats, 3)
        # DDIM only: the bf16 path is a latency option; DDPM-100 would only scale it by 10.
        fast.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
        out["bf16"]["ddim10"] = time_predict(
            fast, obs, 10, args.repeats, args.warmup, autocast=True, label=f"{variant} bf16 ddim10"
        )
        # Accuracy of the fast path: same seed, DDIM (deterministic given the initial noise).
        policy.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
        fast.noise_scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config)
        ref = policy.predict_action(
            obs, generator=torch.Generator().manual_seed(0), num_inference_steps=10
        )["action"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fast.predict_action(
                obs, generator=torch.Generator().manual_seed(0), num_inference_steps=10
            )["action"]
        out["bf16_max_abs_action_diff"] = (low - ref).abs().max().item()
        out["action_scale"] = ref.abs().max().item()
    out["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def report(results: list[dict]) -> None:
    def fmt(r):
        return f"{r['median_ms']:9.1f} {r['p90_ms']:9.1f}"

    print(f"\nthreads: {results[0]['threads']}   (median / p90 in ms, batch 1)")
    for res in results:
        step = res["unet_step_fp32"]["cached_cond"]["median_ms"]
        print(
            f"\n== {res['variant']}  encoder {res['params_M']['encoder']:.2f} M params, "
            f"UNet {res['params_M']['unet']:.3f} M, peak RSS {res['peak_rss_MiB']:.0f} MiB"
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
            print(
                f"  UNet step bf16 weights: median {bf['median_ms']:.1f} ms "
                f"(min {bf['min_ms']:.1f}); bf16 max |action diff| "
                f"{res['bf16_max_abs_action_diff']:.2e} (action scale "
                f"{res['action_scale']:.2f})"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="10 runs each, 1 warm-up")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--unet-repeats", type=int, default=100)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--bf16", action="store_true", help="also time bf16 inference")
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--unet-only", action="store_true", help="only the UNet step timing")
    parser.add_argument("--json", default=None, help="write the results to this file")
    parser.add_argument("--worker", choices=list(VARIANTS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.quick:
        args.repeats, args.warmup, args.unet_repeats = 10, 1, 30
    if args.threads:
        torch.set_num_threads(args.threads)

    if args.worker:
        print(json.dumps(worker(args.worker, args)))
        return
    results = []
    passthrough = [a for a in sys.argv[1:] if a != "--variants" and a not in VARIANTS]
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
