"""benchmarks/gpu_check.sh end to end with a stand-in interpreter (no torch, ~1 s).

The stand-in writes canned benchmark JSON for each step and fails the compiled-inference
step; the real interpreter writes the summary. Checked: the arguments each step gets, that a
failed step is recorded with the end of its log and the steps after it still run, and the
figures beside their targets in summary.json.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.sh"

STUB = """#!{python}
import json, os, sys
args = sys.argv[1:]
if args[0].endswith("gpu_check.py") and args[1] == "summary":
    os.execv({python!r}, [{python!r}, *args])
with open(os.environ["ARGV_LOG"], "a") as f:
    f.write(" ".join(args) + "\\n")
if args[0].endswith("gpu_check.py"):
    out = args[2]
    json.dump({{"device_name": "NVIDIA H100 80GB HBM3", "torch": "2.11.0", "torch_cuda": "13.0"}},
              open(os.path.join(out, "env.json"), "w"))
    sys.exit(0)
path = args[args.index("--json") + 1]
if "--compile" in args:
    print("compiling ...\\nRuntimeError: boom")
    sys.exit(3)
if args[0].endswith("bench_inference.py"):
    total = lambda ms: {{"total": {{"median_ms": ms, "p99_ms": ms + 1}},
                        "encoder": {{"median_ms": 1.0}}}}
    result = [{{"variant": "multi_view_torque", "fp32": {{"ddpm100": total(120.0),
               "ddim10": total(14.0)}}, "bf16": {{"ddim10": total(9.0)}},
               "bf16_max_abs_action_diff": 0.01, "action_scale": 2.0,
               "unet_step_fp32": {{"cached_cond": {{"median_ms": 1.1}}}}}}]
else:
    bf16 = "bf16" in args
    result = [{{"preset": "thesis", "batch_size": 64, "timed_steps": 300,
               "mixed_precision": "bf16" if bf16 else "no",
               "step_s_median": 0.12 if bf16 else 0.24, "loss0": 1.0, "peak_gpu_gib": 20.0}}]
json.dump(result, open(path, "w"))
"""


@pytest.mark.skipif(shutil.which("timeout") is None, reason="needs coreutils' timeout")
def test_gpu_check_script_records_steps_and_targets(tmp_path):
    stub = tmp_path / "python"
    stub.write_text(STUB.format(python=sys.executable))
    stub.chmod(0o755)
    out = tmp_path / "out"
    argv_log = tmp_path / "argv.txt"
    env = {**os.environ, "PYTHON": str(stub), "ARGV_LOG": str(argv_log), "DEVICE": "cuda",
           "SMOKE": "0", "WHEELS": str(tmp_path)}
    env.pop("OUT", None)
    proc = subprocess.run(["bash", str(SCRIPT), str(out)], env=env, capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr

    calls = argv_log.read_text().splitlines()
    assert [c.split()[0].rsplit("/", 1)[-1] for c in calls] == [
        "gpu_check.py", "bench_inference.py", "bench_inference.py",
        "bench_train_step.py", "bench_train_step.py"]
    assert "--bf16" in calls[1] and "--frame-cache" in calls[1] and "--device cuda" in calls[1]
    assert "--compile" in calls[2]
    for call, precision in zip(calls[3:], ("no", "bf16"), strict=True):
        assert "--presets thesis --batch-size 64" in call
        assert f"--mixed-precision {precision} " in call and "--no-baseline" in call

    summary = json.loads((out / "summary.json").read_text())
    assert summary["device_name"] == "NVIDIA H100 80GB HBM3" and summary["targets_apply"]
    steps = summary["steps"]
    assert list(steps) == ["env", "inference", "inference_compiled", "train_fp32", "train_bf16"]
    assert steps["inference_compiled"]["status"] == "failed"
    assert steps["inference_compiled"]["rc"] == 3
    assert "RuntimeError: boom" in steps["inference_compiled"]["error"]
    assert all(steps[s]["status"] == "ok" for s in steps if s != "inference_compiled")
    # the limits of the full run add up to at most 10 minutes, 5 s of grace each included
    assert sum(s["timeout_s"] + 5 for s in steps.values()) <= 600

    targets = summary["targets"]
    assert targets["ddpm100_chunk_ms"]["best"] == 120.0
    assert targets["ddpm100_chunk_ms"]["met"] is False
    assert targets["ddim10_chunk_ms"]["best"] == 9.0
    assert targets["ddim10_chunk_ms"]["best_source"] == "inference: bf16 eager"
    assert targets["ddim10_chunk_ms"]["met"] is True
    assert targets["train_step_bf16_s"] == {**targets["train_step_bf16_s"], "best": 0.12,
                                            "met": True}
    speedup = next(f for f in summary["figures"] if f["name"] == "train_bf16_speedup")
    assert speedup["value"] == pytest.approx(2.0)
