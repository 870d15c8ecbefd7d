"""Seconds per training step and peak memory: float32 vs bf16 autocast, channels-last on/off.

A step is forward + backward + AdamW step, then the EMA update; it is timed for the CPU-sized
preset and the thesis config, multi_view_torque variant, in float32 and under bf16 autocast
(``training.mixed_precision``), with the image encoders in the default or the channels-last
layout (``policy.obs_encoder.channels_last``).

    python benchmarks/bench_train_step.py                       # both presets, all 4 settings
    python benchmarks/bench_train_step.py --presets cpu_small --steps 5
    python benchmarks/bench_train_step.py --mixed-precision no bf16 --channels-last off

Each preset and setting runs in its own process so that peak RSS is its own. The float32,
default-layout setting is always measured first, and every other setting is reported as a
speed-up against it (baseline s/step / s/step, > 1 is faster). ``loss0`` is the first step's
loss: every process draws the same batch, noise and timesteps, so it shows how far bf16
moves the loss. A batch is drawn once from a synthetic dataset in the kuka_pouring schema
(3 cameras at 240x320, resized by the dataset to the preset's image size) and reused, so data
loading is not part of the figure. On a CPU the thesis preset runs at batch 8 unless
``--batch-size`` says otherwise (at 64 it needs ~20 GB).

``--warmup N`` runs N untimed steps first (default 1); ``--max-seconds S`` stops timing a
setting once its timed steps took S seconds (``--steps`` stays the upper bound), so a run on
unknown hardware fits a time limit; ``--no-baseline`` times only the settings named (no
float32 run first, no speed-up); ``--json PATH`` writes the results. On CUDA each result also
has the device's name and ``torch.cuda.max_memory_allocated`` / ``max_memory_reserved``:

    python benchmarks/bench_train_step.py --device cuda --presets thesis --batch-size 64 \
        --mixed-precision bf16 --channels-last off --no-baseline --warmup 3 --steps 1000 \
        --max-seconds 60 --json train_bf16.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_STEPS = {"cpu_small": 5, "thesis": 2}
CPU_BATCH_SIZE = {"thesis": 8}  # the preset's 64 does not fit a small machine's memory
BASELINE = ("no", "off")  # (mixed precision, channels-last)


def _mem_available_gib() -> float:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def measure(
    preset: str, steps: int, batch_size: int | None, threads: int | None, extra: list[str],
    device_name: str = "cpu", mixed_precision: str = "no", channels_last: str = "off",
    warmup: int = 1, max_seconds: float | None = None,
) -> dict:
    import torch
    from hydra import compose, initialize_config_dir
    from torch.utils.data import DataLoader

    from diffpour.common.config import instantiate
    from diffpour.common.precision import autocast
    from diffpour.common.pytorch_util import to_device
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
    from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
        TrainDiffusionUnetHybridWorkspace,
    )

    with tempfile.TemporaryDirectory() as tmp:
        data = write_synthetic_pouring_dataset(Path(tmp) / "bench.zarr", n_episodes=2,
                                               episode_length=40, seed=0)
        overrides = ["task=kuka_pouring", f"+experiment={preset}", "obs=multi_view_torque",
                     f"task.dataset_path={data}", "logging.mode=disabled",
                     "training.device=cpu", f"training.mixed_precision={mixed_precision}",
                     f"policy.obs_encoder.channels_last={channels_last == 'on'}"]
        if threads:  # applied by the workspace before it builds the model
            overrides.append(f"training.num_threads={threads}")
        if batch_size:
            overrides.append(f"dataloader.batch_size={batch_size}")
        overrides += extra
        with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
            cfg = compose(config_name="train_diffusion_unet_hybrid", overrides=overrides)
        workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=Path(tmp) / "run")
        dataset = instantiate(cfg.task.dataset)
        normalizer = dataset.get_normalizer()
        workspace.model.set_normalizer(normalizer)
        workspace.ema_model.set_normalizer(normalizer)
        batch_size = cfg.dataloader.batch_size
        loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True)
        if len(loader) == 0:  # a small dataset: repeat windows to fill one batch
            loader = DataLoader(torch.utils.data.ConcatDataset([dataset] * batch_size),
                                batch_size=batch_size, shuffle=True, drop_last=True)
        device = torch.device(device_name)
        batch = to_device(next(iter(loader)), device)

        model, optimizer, ema = workspace.model, workspace.optimizer, workspace.ema
        model.to(device)
        workspace.ema_model.to(device)

        def sync():
            if device.type == "cuda":
                torch.cuda.synchronize(device)

        model.train()
        n_params = sum(p.numel() for p in model.parameters())
        step_times, ema_times, losses = [], [], []
        timed = 0.0
        # the first steps (untimed) warm up allocators and kernels
        for i in range(warmup + steps):
            sync()
            start = time.perf_counter()
            with autocast(workspace.mixed_precision, device):
                loss = model.compute_loss(batch)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            sync()
            mid = time.perf_counter()
            ema.step(model)
            sync()
            end = time.perf_counter()
            losses.append(loss.item())
            if i >= warmup:
                step_times.append(mid - start)
                ema_times.append(end - mid)
                timed += end - start
            print(f"{preset} {mixed_precision}/channels_last={channels_last} step {i}: "
                  f"{mid - start:.3f} s (+ EMA {end - mid:.3f} s)", file=sys.stderr, flush=True)
            if max_seconds is not None and step_times and timed >= max_seconds:
                break
    step_times.sort()
    cuda = device.type == "cuda"
    return {
        "preset": " ".join([preset, *extra]),
        "mixed_precision": mixed_precision,
        "channels_last": channels_last,
        "loss0": losses[0],
        "loss_dtype": str(loss.dtype),
        "batch_size": int(batch_size),
        "image_shape": list(cfg.task.image_shape),
        "crop_shape": list(cfg.crop_shape),
        "down_dims": list(cfg.policy.down_dims),
        "parameters": n_params,
        "torch_threads": torch.get_num_threads(),
        "warmup_steps": warmup,
        "timed_steps": len(step_times),
        "step_s_median": step_times[len(step_times) // 2],
        "step_s_min": step_times[0],
        "step_s_p90": step_times[min(len(step_times) - 1, round(0.9 * (len(step_times) - 1)))],
        "ema_s_median": sorted(ema_times)[len(ema_times) // 2],
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if cuda else "cpu",
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "peak_gpu_gib": torch.cuda.max_memory_allocated(device) / 2**30 if cuda else None,
        "peak_gpu_reserved_gib": (torch.cuda.max_memory_reserved(device) / 2**30
                                  if cuda else None),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu_small", "thesis"])
    parser.add_argument("--steps", type=int, default=None, help="timed steps per preset")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    parser.add_argument("--max-seconds", type=float, default=None,
                        help="stop timing a setting once its timed steps took this long")
    parser.add_argument("--no-baseline", action="store_true",
                        help="time only the settings named (no float32 baseline run first)")
    parser.add_argument("--json", default=None, help="write the results to this file")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="override the preset's (default on a CPU: thesis 8)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    parser.add_argument("--mixed-precision", nargs="+", choices=["no", "bf16"],
                        default=["no", "bf16"], help="training.mixed_precision values to time")
    parser.add_argument("--channels-last", nargs="+", choices=["off", "on"],
                        default=["off", "on"], help="policy.obs_encoder.channels_last to time")
    parser.add_argument("--override", action="append", default=[],
                        help="extra config override, e.g. rgb_model=resnet18 (repeatable)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        preset = args.presets[0]
        steps = args.steps or DEFAULT_STEPS.get(preset, 3)
        batch_size = args.batch_size
        if batch_size is None and args.device == "cpu":
            batch_size = CPU_BATCH_SIZE.get(preset)
        result = measure(preset, steps, batch_size, args.threads, args.override, args.device,
                         args.mixed_precision[0], args.channels_last[0], args.warmup,
                         args.max_seconds)
        print(json.dumps(result))
        return

    settings = [(mp, cl) for mp in args.mixed_precision for cl in args.channels_last]
    if not args.no_baseline:
        settings = [BASELINE] + [s for s in settings if s != BASELINE]
    print(f"MemAvailable before: {_mem_available_gib():.1f} GiB", file=sys.stderr)
    results = []
    for preset in args.presets:
        for mixed_precision, channels_last in settings:
            cmd = [sys.executable, __file__, "--child", "--presets", preset,
                   "--device", args.device, "--mixed-precision", mixed_precision,
                   "--channels-last", channels_last, "--warmup", str(args.warmup)]
            for flag, value in (("--steps", args.steps), ("--batch-size", args.batch_size),
                                ("--threads", args.threads), ("--max-seconds", args.max_seconds)):
                if value is not None:
                    cmd += [flag, str(value)]
            for override in args.override:
                cmd += ["--override", override]
            out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True,
                                 env={**os.environ, "WANDB_MODE": "disabled"}).stdout
            result = json.loads(out.strip().splitlines()[-1])
            if (mixed_precision, channels_last) == BASELINE:
                baseline = result
            if not args.no_baseline:
                result["speedup_vs_fp32"] = baseline["step_s_median"] / result["step_s_median"]
                result["loss0_diff_vs_fp32"] = result["loss0"] - baseline["loss0"]
            results.append(result)

    print(f"{'preset':<24} {'precision':>9} {'ch.last':>7} {'batch':>5} {'image':>9} "
          f"{'params':>12} {'s/step':>8} {'speedup':>7} {'EMA s':>7} {'peak RSS GiB':>12} "
          f"{'loss0':>8}")
    for r in results:
        image = "x".join(str(v) for v in r["image_shape"][1:])
        speedup = f"{r['speedup_vs_fp32']:>6.2f}x" if "speedup_vs_fp32" in r else f"{'-':>7}"
        gpu = f"  peak GPU {r['peak_gpu_gib']:.2f} GiB" if r.get("peak_gpu_gib") else ""
        print(f"{r['preset']:<24} {r['mixed_precision']:>9} {r['channels_last']:>7} "
              f"{r['batch_size']:>5} {image:>9} {r['parameters']:>12,} "
              f"{r['step_s_median']:>8.3f} {speedup} "
              f"{r['ema_s_median']:>7.3f} {r['peak_rss_gib']:>12.2f} {r['loss0']:>8.4f}{gpu}")
    print(json.dumps(results, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
