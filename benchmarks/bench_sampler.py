"""Executed-chunk error and time per chunk of a trained checkpoint under several samplers.

Is DDIM's larger action error a defect of the sampler or of an under-trained model? This
samples the same validation windows of the checkpoint's own dataset with DDPM and DDIM at
several step counts (same noise schedule, the checkpoint's prediction type) and prints, per
sampler, the executed chunk's mean absolute joint error [rad], the hold-still baseline on the
same windows and the median seconds per ``predict_action`` call at batch 1.

    python benchmarks/bench_sampler.py --checkpoint outputs/.../checkpoints/latest.ckpt
    python benchmarks/bench_sampler.py --checkpoint ... --samplers ddpm:100 ddim:10 ddim:100
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from diffpour.common.checkpoint import load_checkpoint  # noqa: E402
from diffpour.common.config import instantiate  # noqa: E402
from diffpour.env_runner.offline_eval import OfflineActionErrorRunner  # noqa: E402
from diffpour.policy.loading import config_from_checkpoint, load_policy  # noqa: E402

SCHEDULERS = {"ddpm": "ddpm.yaml", "ddim": "ddim.yaml"}


def make_scheduler(kind: str, prediction_type: str):
    node = OmegaConf.load(REPO / "conf" / "noise_scheduler" / SCHEDULERS[kind])
    node.prediction_type = prediction_type
    return instantiate(node)


def latency_s(policy, obs, steps: int, repeats: int) -> float:
    one = {k: v[:1] for k, v in obs.items()}
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        policy.predict_action(one, num_inference_steps=steps)
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--samplers", nargs="+",
                        default=["ddpm:100", "ddpm:20", "ddim:100", "ddim:20", "ddim:10"])
    parser.add_argument("--max-windows", type=int, default=512)
    parser.add_argument("--window-stride", type=int, default=4)
    parser.add_argument("--latency-repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    checkpoint = load_checkpoint(args.checkpoint)
    cfg = config_from_checkpoint(checkpoint)
    policy = load_policy(checkpoint, cfg, use_ema=True, source=args.checkpoint)
    prediction_type = policy.noise_scheduler.config.prediction_type
    dataset = instantiate(cfg.task.dataset)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        runner = OfflineActionErrorRunner(tmp, dataset, window_stride=args.window_stride,
                                          max_windows=args.max_windows, batch_size=64)
        sample_obs = next(iter(torch.utils.data.DataLoader(runner._windows(), batch_size=1)))
        for spec in args.samplers:
            kind, steps = spec.split(":")
            policy.noise_scheduler = make_scheduler(kind, prediction_type)
            policy.num_inference_steps = int(steps)
            metrics = runner.run(policy)
            rows.append({
                "sampler": spec,
                "chunk_error": metrics["offline/chunk_error"],
                "hold_still_error": metrics["offline/hold_still_error"],
                "chunk_error_vs_hold_still": metrics["offline/chunk_error_vs_hold_still"],
                "latency_s": latency_s(policy, sample_obs["obs"], int(steps),
                                       args.latency_repeats),
            })
            print(json.dumps(rows[-1]), flush=True)
    print(f"\n{prediction_type} prediction, {int(metrics['offline/n_windows'])} validation "
          f"windows, {torch.get_num_threads()} threads")
    print("| sampler | chunk error [rad] | hold still [rad] | ratio | s per chunk (batch 1) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['sampler']} | {r['chunk_error']:.4f} | {r['hold_still_error']:.4f} | "
              f"{r['chunk_error_vs_hold_still']:.2f} | {r['latency_s']:.3f} |")


if __name__ == "__main__":
    main()
