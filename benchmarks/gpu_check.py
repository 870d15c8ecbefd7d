"""The two Python ends of ``benchmarks/gpu_check.sh``: the environment, and the summary.

    python benchmarks/gpu_check.py env OUT_DIR       # OUT_DIR/env.json: device, versions, imports
    python benchmarks/gpu_check.py summary OUT_DIR   # OUT_DIR/summary.json from the steps' files

``summary`` reads ``steps.tsv`` (one line per step that the shell script ran: name, exit code,
seconds, time limit), each step's ``<name>.json`` and, for a failed step, the end of
``<name>.log``; it imports nothing outside the standard library, so it also runs where torch
does not import. Each figure is set beside its target (the targets are for one H100;
``targets_apply`` says whether the device is one).
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

# (name, target, unit, what it is)
TARGETS = {
    "ddpm100_chunk_ms": (50.0, "ms", "one action chunk, DDPM 100 steps, batch 1, thesis config"),
    "ddim10_chunk_ms": (10.0, "ms", "one action chunk, DDIM 10 steps, batch 1, thesis config"),
    "train_step_bf16_s": (0.15, "s", "thesis-config training step, batch 64, bf16 autocast"),
}
TARGET_DEVICE = "H100"
PACKAGES = ["torch", "numpy", "diffusers", "huggingface-hub", "hydra-core", "omegaconf",
            "antlr4-python3-runtime", "zarr", "numcodecs", "donfig", "google-crc32c",
            "imagecodecs", "opencv-python-headless", "safetensors", "tqdm", "pillow"]
# What the benchmarks import (bench_inference: the policy; bench_train_step: the workspace).
MODULES = ["torch", "diffusers", "hydra", "omegaconf", "zarr", "numcodecs", "imagecodecs", "cv2",
           "diffpour.policy.diffusion_unet_hybrid_image_policy",
           "diffpour.dataset.synthetic",
           "diffpour.workspace.train_diffusion_unet_hybrid_workspace"]
LOG_TAIL_LINES = 25


def environment() -> dict:
    env: dict = {
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "git_commit": os.environ.get("GPU_CHECK_COMMIT") or None,
        "packages": {},
        "imports": {},
    }
    for name in PACKAGES:
        try:
            env["packages"][name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            env["packages"][name] = None
    for module in MODULES:
        try:
            importlib.import_module(module)
            env["imports"][module] = "ok"
        except Exception as exc:  # recorded: which wheels a next run must bring
            env["imports"][module] = f"{type(exc).__name__}: {exc}"
    try:
        import torch
    except Exception as exc:
        env["torch_error"] = f"{type(exc).__name__}: {exc}"
        return env
    env.update({
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "cuda_available": torch.cuda.is_available(),
        "torch_threads": torch.get_num_threads(),
        "matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
    })
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        env.update({
            "device_name": props.name,
            "device_count": torch.cuda.device_count(),
            "capability": f"{props.major}.{props.minor}",
            "multiprocessors": props.multi_processor_count,
            "memory_gib": props.total_memory / 2**30,
        })
        try:
            env["driver"] = subprocess.run(
                ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                capture_output=True, text=True, timeout=20,
            ).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            env["driver"] = None
    else:
        env["device_name"] = "cpu"
    return env


def _load(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def read_steps(out: Path) -> dict[str, dict]:
    """steps.tsv -> {name: {status, rc, seconds, timeout_s[, error]}}, in the order run."""
    steps: dict[str, dict] = {}
    table = out / "steps.tsv"
    lines = table.read_text().splitlines() if table.is_file() else []
    for line in lines:
        fields = line.split("\t")
        if len(fields) < 4 or fields[0] == "step":
            continue
        name, rc, seconds, limit = fields[:4]
        step = {"rc": int(rc) if rc.lstrip("-").isdigit() else None,
                "seconds": float(seconds), "timeout_s": float(limit)}
        if rc == "skipped":
            step["status"] = "skipped"
            step["reason"] = fields[4] if len(fields) > 4 else ""
        elif step["rc"] == 0 and (name in ("wheels", "env") or
                                  (out / f"{name}.json").is_file()):
            step["status"] = "ok"
        else:
            # 124: timeout's limit, 137: its KILL after the grace period
            step["status"] = "timeout" if step["rc"] in (124, 137) else "failed"
            if step["rc"] == 0:
                step["error"] = f"exit code 0 but no {name}.json"
            else:
                step["error"] = _tail(out / f"{name}.log")
        steps[name] = step
    return steps


def _ms(result: dict | None, *keys: str) -> float | None:
    node = result
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node if isinstance(node, (int, float)) else None


def _variant(results, variant: str = "multi_view_torque") -> dict | None:
    if not isinstance(results, list):
        return None
    return next((r for r in results if r.get("variant") == variant), None)


def figures(out: Path) -> list[dict]:
    """Every figure of the steps' JSON files that a target or the report speaks of."""
    rows = []

    def add(name, source, value, unit, **extra):
        if value is not None:
            rows.append({"name": name, "source": source, "value": value, "unit": unit, **extra})

    for step, label in (("inference", "eager"), ("inference_compiled", "compiled")):
        res = _variant(_load(out / f"{step}.json"))
        if res is None:
            continue
        for sched in ("ddpm100", "ddim10"):
            add(f"{sched}_chunk_ms", f"{step}: fp32 {label}",
                _ms(res, "fp32", sched, "total", "median_ms"), "ms",
                p99=_ms(res, "fp32", sched, "total", "p99_ms"),
                encoder_ms=_ms(res, "fp32", sched, "encoder", "median_ms"))
        add("ddim10_chunk_ms", f"{step}: bf16 {label}",
            _ms(res, "bf16", "ddim10", "total", "median_ms"), "ms",
            p99=_ms(res, "bf16", "ddim10", "total", "p99_ms"),
            action_diff_rel=(res["bf16_max_abs_action_diff"] / res["action_scale"]
                             if res.get("action_scale") else None))
        add("ddim10_chunk_ms", f"{step}: fp32 {label}, frame cache (one new frame per call)",
            _ms(res, "frame_cache", "fp32", "total", "median_ms"), "ms",
            p99=_ms(res, "frame_cache", "fp32", "total", "p99_ms"))
        add("unet_step_ms", f"{step}: fp32 {label}, cached condition",
            _ms(res, "unet_step_fp32", "cached_cond", "median_ms"), "ms")
        add("peak_cuda_mib", f"{step}", res.get("peak_cuda_MiB"), "MiB")
    train = {}
    for step, precision in (("train_fp32", "fp32"), ("train_bf16", "bf16")):
        results = _load(out / f"{step}.json")
        res = results[0] if isinstance(results, list) and results else None
        if res is None:
            continue
        train[precision] = res
        add(f"train_step_{precision}_s", f"{step}: {res.get('preset')} batch "
            f"{res.get('batch_size')}, median of {res.get('timed_steps')} steps",
            res.get("step_s_median"), "s",
            target_config=res.get("preset") == "thesis" and res.get("batch_size") == 64,
            p90=res.get("step_s_p90"),
            ema_s=res.get("ema_s_median"), peak_gpu_gib=res.get("peak_gpu_gib"),
            peak_rss_gib=res.get("peak_rss_gib"), loss0=res.get("loss0"))
    if "fp32" in train and "bf16" in train:
        add("train_bf16_speedup", "train_fp32 / train_bf16 median s/step",
            train["fp32"]["step_s_median"] / train["bf16"]["step_s_median"], "x",
            loss0_diff=train["bf16"]["loss0"] - train["fp32"]["loss0"])
    return rows


def summary(out: Path) -> dict:
    env = _load(out / "env.json") or {}
    rows = figures(out)
    device = env.get("device_name") or "unknown"
    targets = {}
    for name, (target, unit, what) in TARGETS.items():
        # Inference always runs the thesis config; a training figure must be thesis at 64.
        candidates = [r for r in rows if r["name"] == name and r.get("target_config", True)]
        best = min(candidates, key=lambda r: r["value"], default=None)
        for row in candidates:
            row["target"] = target
            row["met"] = row["value"] <= target
        targets[name] = {
            "what": what, "target": target, "unit": unit,
            "best": best["value"] if best else None,
            "best_source": best["source"] if best else None,
            "met": best["value"] <= target if best else None,
        }
    return {
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "out_dir": str(out),
        "smoke": os.environ.get("SMOKE", "0") not in ("", "0"),
        "device_arg": os.environ.get("DEVICE"),
        "device_name": device,
        "targets_apply": TARGET_DEVICE in device,
        "torch": env.get("torch"),
        "torch_cuda": env.get("torch_cuda"),
        "cudnn": env.get("cudnn"),
        "driver": env.get("driver"),
        "python": env.get("python"),
        "git_commit": env.get("git_commit"),
        "imports_failed": {m: e for m, e in env.get("imports", {}).items() if e != "ok"},
        "steps": read_steps(out),
        "targets": targets,
        "figures": rows,
    }


def print_summary(s: dict) -> None:
    print(f"\ndevice: {s['device_name']}  torch {s['torch']}  CUDA {s['torch_cuda']}  "
          f"driver {s['driver']}" + ("  (SMOKE: tiny settings)" if s["smoke"] else ""))
    for name, step in s["steps"].items():
        note = step.get("reason") or (step.get("error", "").splitlines() or [""])[-1]
        print(f"  step {name:<20} {step['status']:<8} {step['seconds']:7.1f} s "
              f"(limit {step['timeout_s']:.0f} s) {note}"[:160])
    scope = "" if s["targets_apply"] else f" (targets are for an {TARGET_DEVICE})"
    print(f"\nfigure vs target{scope}:")
    for row in s["figures"]:
        target = ""
        if "target" in row:
            target = (f"  target <= {row['target']:g} {row['unit']}: "
                      f"{'met' if row['met'] else 'NOT met'}")
        print(f"  {row['name']:<20} {row['value']:10.3f} {row['unit']:<3} "
              f"{row['source']}{target}")
    for name, t in s["targets"].items():
        if t["best"] is None:
            print(f"  {name:<20} {'-':>10}     no figure of the target's configuration "
                  "(step failed or skipped, or SMOKE)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["env", "summary"])
    parser.add_argument("out_dir", type=Path)
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.what == "env":
        result = environment()
        path = args.out_dir / "env.json"
    else:
        result = summary(args.out_dir)
        path = args.out_dir / "summary.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    if args.what == "summary":
        print_summary(result)
    else:
        print(json.dumps(result, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
