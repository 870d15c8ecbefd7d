"""One episode of a replay buffer as a video: the cameras side by side, the signals under them.

    python -m diffpour.dataset.view PATH episode=N [out=FILE.mp4] [cameras=K1,K2] [fps=F]

Each frame shows the episode's camera images at that step on top and, under them, the joint
torques of both arms, the gripper commands of the action and (in the simulator's stores) the
expert's phase over the whole episode, with a cursor at the current step. The time axis is
``data/timestamp`` from the episode's first step where the store has it, else step / rate.
The video plays at the store's control rate (``fps=`` overrides it), one frame per step.

``cameras`` defaults to every camera array of the store (uint8 T x H x W x C); ``out`` to
``<store name>_episode<N>.mp4`` in the working directory. Works on the stores
``python -m diffpour.dataset.info`` reads.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from diffpour.common.cli import parse_path_and_options, run_command
from diffpour.common.codecs import is_image_array
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.schema import (
    ARMS,
    GRIPPERS,
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    ROBOT_STATE_DIM,
    arm_joint_slice,
)
from diffpour.dataset.info import recording_rate

DEFAULT_FPS = 10.0  # when the store records no rate and no fps= is given
MIN_WIDTH = 720  # narrower camera rows are scaled up so the plots stay readable
HEADER_HEIGHT = 22
PANEL_HEIGHT = 110
AXIS_HEIGHT = 34  # the time axis' ticks and label under the last panel
TOP_MARGIN = 12  # above the first panel: the step, time and phase of the frame
READ_BLOCK = 64  # camera steps decoded per read
TORQUE_KEYS = ("joint_torque", "external_torque")
CAMERA_NAMES = {"camera_0": "top", "camera_1": "left wrist", "camera_2": "right wrist"}
CURSOR_BGR = (30, 30, 30)
OPTIONS = ("episode", "out", "cameras", "fps")


class ViewError(ValueError):
    """A request the store cannot serve (episode out of range, missing key, bad option)."""


@dataclass
class _Panel:
    title: str
    series: list[tuple[str, np.ndarray]]  # (label, (T,) values)
    kind: str = "lines"  # lines | grippers | phase
    height: int = PANEL_HEIGHT
    tick_names: dict[int, str] | None = None


# ------------------------------------------------------------------------------ store reading
def default_output(path: str | os.PathLike, episode: int) -> Path:
    """``<store name>_episode<N>.mp4`` in the working directory."""
    name = Path(path).name
    for suffix in (".zip", ".zarr"):
        name = name.removesuffix(suffix)
    return Path(f"{name or 'store'}_episode{episode}.mp4")


def camera_keys(buffer: ReplayBuffer) -> list[str]:
    """The store's camera arrays, in key order."""
    return [k for k in buffer.keys() if is_image_array(buffer[k].shape, buffer[k].dtype)]


def _phase_names(buffer: ReplayBuffer) -> list[str]:
    """The store's own record of its expert's phases; else the expert's present ones."""
    names = buffer.attrs.get("phase_names")
    if isinstance(names, list) and names:
        return [str(n) for n in names]
    from diffpour.force.ground_truth import simulator_phase_names

    try:
        return simulator_phase_names()
    except ImportError:  # no simulator installed: phases are shown by number
        return []


def _episode_time(buffer: ReplayBuffer, steps: slice, fps: float) -> np.ndarray:
    n = steps.stop - steps.start
    if "timestamp" in buffer:
        stamps = np.asarray(buffer["timestamp"][steps], dtype=np.float64)
        if np.isfinite(stamps).all() and (n < 2 or (np.diff(stamps) >= 0).all()):
            return stamps - stamps[0]
    return np.arange(n, dtype=np.float64) / fps


def _panels(buffer: ReplayBuffer, steps: slice) -> list[_Panel]:
    panels = []
    torque_key = next((k for k in TORQUE_KEYS if k in buffer), None)
    if torque_key is not None:
        torque = np.asarray(buffer[torque_key][steps], dtype=np.float64)
        if torque.ndim == 2 and torque.shape[1] == N_ARM_JOINTS:
            for arm in ARMS:
                start = arm_joint_slice(arm).start
                panels.append(_Panel(
                    f"{arm} {torque_key} [Nm]",
                    [(f"j{j + 1}", torque[:, start + j]) for j in range(JOINTS_PER_ARM)],
                ))
        elif torque.ndim == 2:
            panels.append(_Panel(f"{torque_key} [Nm]", [
                (f"{j}", torque[:, j]) for j in range(torque.shape[1])]))
    # Gripper commands: the GRIPPERS columns of the action, as of robot_state.
    for key in ("action", "robot_state"):
        if key in buffer and buffer[key].ndim == 2 and buffer[key].shape[1] == ROBOT_STATE_DIM:
            grippers = np.asarray(buffer[key][steps], dtype=np.float64)[:, GRIPPERS]
            panels.append(_Panel(
                f"gripper command ({key})",
                [(arm, grippers[:, i]) for i, arm in enumerate(ARMS)],
                kind="grippers",
            ))
            break
    if "phase" in buffer and buffer["phase"].ndim == 1:
        phase = np.asarray(buffer["phase"][steps]).astype(np.int64)
        names = _phase_names(buffer)
        present = sorted({int(p) for p in phase})
        panels.append(_Panel(
            "phase", [("phase", phase.astype(np.float64))], kind="phase",
            height=max(PANEL_HEIGHT, 30 + 11 * len(present)),
            tick_names={p: names[p] if 0 <= p < len(names) else str(p) for p in present},
        ))
    return panels


# ----------------------------------------------------------------------------------- layout
def _camera_layout(buffer: ReplayBuffer, cameras: Sequence[str]) -> tuple[list[tuple], int, int]:
    """Where each camera goes: [(key, x, width)], the row's height and width (even, so every
    codec takes it)."""
    height = max(buffer[k].shape[1] for k in cameras)
    widths = [buffer[k].shape[2] * height / buffer[k].shape[1] for k in cameras]
    scale = max(1.0, MIN_WIDTH / sum(widths))
    height = round(height * scale)
    widths = [round(w * scale) for w in widths]
    places, x = [], 0
    for key, width in zip(cameras, widths, strict=True):
        places.append((key, x, width))
        x += width
    return places, height + height % 2, x + x % 2


def _plot_background(panels: list[_Panel], t: np.ndarray, width: int):
    """The plots drawn once (BGR image), each panel's pixel rows, and the cursor's column at
    every step."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    height = sum(p.height for p in panels) + AXIS_HEIGHT + TOP_MARGIN
    height += height % 2
    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    labels = max([len(n) for p in panels for n in (p.tick_names or {}).values()], default=3)
    left, right = (20 + 6 * max(labels, 6)) / width, 1 - 64 / width
    top, bottom = 1 - TOP_MARGIN / height, AXIS_HEIGHT / height
    span = top - bottom
    axes, y = [], top
    total = sum(p.height for p in panels)
    t_end = float(t[-1]) if len(t) > 1 and t[-1] > t[0] else float(t[0]) + 1.0
    for i, panel in enumerate(panels):
        h = span * panel.height / total
        ax = fig.add_axes((left, y - h + 0.012 * span, right - left, h - 0.024 * span),
                          sharex=axes[0] if axes else None)
        y -= h
        axes.append(ax)
        if panel.kind == "phase":
            ax.step(t, panel.series[0][1], where="post", color="tab:purple", lw=1.2)
            ticks = sorted(panel.tick_names)
            ax.set_yticks(ticks, [panel.tick_names[p] for p in ticks], fontsize=6)
            ax.set_ylim(ticks[0] - 0.6, ticks[-1] + 0.6)
            ax.invert_yaxis()  # the first phase on top, as the episode reads
        else:
            for j, (label, values) in enumerate(panel.series):
                ax.plot(t, values, lw=1.0, label=label, color=f"C{j % 10}")
            if panel.kind == "grippers":
                ax.set_ylim(-0.08, 1.08)
            ax.legend(loc="center left", bbox_to_anchor=(1.005, 0.5), fontsize=6,
                      frameon=False, handlelength=1.2, labelspacing=0.2)
            ax.tick_params(axis="y", labelsize=6)
        ax.set_title(panel.title, fontsize=7, loc="left", pad=2)
        ax.grid(alpha=0.3, lw=0.5)
        ax.tick_params(axis="x", labelsize=7, labelbottom=i == len(panels) - 1)
    axes[0].set_xlim(float(t[0]), t_end)
    axes[-1].set_xlabel("time [s]", fontsize=7, labelpad=1)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    if rgba.shape[:2] != (height, width):  # rounding of the figure size
        rgba = cv2.resize(rgba, (width, height), interpolation=cv2.INTER_AREA)
    background = np.ascontiguousarray(rgba[..., 2::-1])  # RGBA -> BGR
    rows = []
    for ax in axes:
        box = ax.get_window_extent()
        rows.append((max(0, int(height - box.y1)), min(height - 1, int(height - box.y0))))
    x = axes[0].transData.transform(np.stack([t, np.zeros_like(t)], axis=1))[:, 0]
    return background, rows, np.clip(np.round(x), 0, width - 1).astype(np.int64)


_TO_BGR = {1: cv2.COLOR_GRAY2BGR, 3: cv2.COLOR_RGB2BGR, 4: cv2.COLOR_RGBA2BGR}


def _to_bgr(image: np.ndarray, height: int, width: int) -> np.ndarray:
    image = cv2.cvtColor(image, _TO_BGR[image.shape[-1]])  # 20x a reversed-axis copy's speed
    if image.shape[:2] != (height, width):
        small = image.shape[0] < height
        image = cv2.resize(image, (width, height),
                           interpolation=cv2.INTER_LINEAR if small else cv2.INTER_AREA)
    return image


# ------------------------------------------------------------------------------------ video
def write_episode_video(
    path: str | os.PathLike,
    episode: int,
    out: str | os.PathLike | None = None,
    cameras: Sequence[str] | None = None,
    fps: float | None = None,
) -> dict[str, Any]:
    """Write episode ``episode`` of the store at ``path`` as a video; returns what was written
    (path, frames, width, height, fps, seconds). Raises ViewError (a ValueError) for a request
    the store cannot serve, before anything is written."""
    buffer = ReplayBuffer.open(path)
    n = buffer.n_episodes
    if not -n <= episode < n:
        raise ViewError(f"{path}: episode {episode} out of range, the store has {n} episodes"
                        + (f" (0-{n - 1})" if n else ""))
    episode = episode % n
    found = camera_keys(buffer)
    if cameras is None:
        cameras = found
        if not cameras:
            raise ViewError(f"{path}: no camera array (uint8 T x H x W x C); keys: "
                            f"{buffer.keys()}")
    for key in cameras:
        if key not in buffer:
            raise ViewError(f"{path}: no data key {key!r}; cameras: {found}")
        if key not in found:
            raise ViewError(f"{path}: data/{key} is not a camera array (uint8 T x H x W x C)")
    if fps is None:
        rate = recording_rate(buffer)
        fps = rate["hz"] if rate and rate.get("hz") else None
    if fps is None:
        print(f"view: {path} records no rate; {DEFAULT_FPS:g} fps (give fps= to change)",
              file=sys.stderr)
        fps = DEFAULT_FPS
    if not (math.isfinite(fps) and fps > 0):
        raise ViewError(f"fps must be a positive number, found {fps}")
    out = Path(out) if out is not None else default_output(path, episode)
    if not out.parent.is_dir():
        raise ViewError(f"{out}: no directory {out.parent}")

    steps = buffer.episode_slice(episode)
    length = steps.stop - steps.start
    if length == 0:
        raise ViewError(f"{path}: episode {episode} has no steps")

    started = time.perf_counter()
    t = _episode_time(buffer, steps, fps)
    places, cam_height, width = _camera_layout(buffer, cameras)
    panels = _panels(buffer, steps)
    if panels:
        background, rows, cursor = _plot_background(panels, t, width)
    else:
        background, rows, cursor = np.zeros((0, width, 3), np.uint8), [], None
    phase_panel = next((p for p in panels if p.kind == "phase"), None)

    top = HEADER_HEIGHT + cam_height
    frame = np.zeros((top + background.shape[0], width, 3), dtype=np.uint8)
    header = np.full((HEADER_HEIGHT, width, 3), 32, dtype=np.uint8)
    for key, x, _ in places:
        cv2.putText(header, CAMERA_NAMES.get(key, key), (x + 6, 15), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (235, 235, 235), 1, cv2.LINE_AA)
    height = frame.shape[0]
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                             (width, height))
    if not writer.isOpened():
        out.unlink(missing_ok=True)
        raise ViewError(f"{out}: the video writer cannot write there (an .mp4 name?)")

    def read(block: int) -> dict[str, np.ndarray]:
        return {key: buffer[key][block:min(block + READ_BLOCK, steps.stop)] for key in cameras}

    blocks = range(steps.start, steps.stop, READ_BLOCK)
    reader = ThreadPoolExecutor(max_workers=1)  # decodes the next block while this one encodes
    try:
        pending = reader.submit(read, blocks[0])
        for b, block in enumerate(blocks):
            images = pending.result()
            if b + 1 < len(blocks):
                pending = reader.submit(read, blocks[b + 1])
            for i in range(len(images[cameras[0]])):
                step = block - steps.start + i
                frame[:HEADER_HEIGHT] = header
                for key, x, w in places:
                    frame[HEADER_HEIGHT:HEADER_HEIGHT + cam_height, x:x + w] = _to_bgr(
                        images[key][i], cam_height, w)
                if panels:
                    frame[top:] = background
                    for y0, y1 in rows:
                        cv2.line(frame, (int(cursor[step]), top + y0),
                                 (int(cursor[step]), top + y1), CURSOR_BGR, 2)
                text = f"episode {episode}  step {step}/{length - 1}  t {t[step]:.2f} s"
                if phase_panel is not None:
                    text += f"  {phase_panel.tick_names[int(phase_panel.series[0][1][step])]}"
                # Over the first panel's title row when there are plots, else in the header.
                size = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)[0][0]
                cv2.putText(frame, text, (width - 10 - size, top + 13 if panels else 15),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20) if panels else
                            (235, 235, 235), 1, cv2.LINE_AA)
                writer.write(frame)
    except BaseException:
        writer.release()
        out.unlink(missing_ok=True)
        raise
    finally:
        reader.shutdown(cancel_futures=True)
    writer.release()
    return {
        "path": str(out), "frames": length, "width": width, "height": height,
        "fps": float(fps), "seconds": time.perf_counter() - started,
    }


# ------------------------------------------------------------------------------ command line
def parse_options(argv: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """``PATH key=value ...`` into the path and the keyword arguments of write_episode_video."""
    path, options, _ = parse_path_and_options(argv, OPTIONS)
    if "episode" not in options:
        raise ViewError("give the episode: episode=N")
    try:
        options["episode"] = int(options["episode"])
    except ValueError:
        raise ViewError(f"episode must be an integer, found {options['episode']!r}") from None
    if "fps" in options:
        try:
            options["fps"] = float(options["fps"])
        except ValueError:
            raise ViewError(f"fps must be a number, found {options['fps']!r}") from None
    if "cameras" in options:
        options["cameras"] = [c for c in options["cameras"].split(",") if c]
        if not options["cameras"]:
            raise ViewError("cameras= names no key")
    return path, options


def _view_command(argv: list[str]) -> str:
    path, options = parse_options(argv)
    return _summary(write_episode_video(path, **options))


def main(argv: list[str] | None = None) -> int:
    return run_command("view", __doc__, argv, _view_command)


def _summary(written: Mapping[str, Any]) -> str:
    rate = written["frames"] / written["seconds"] if written["seconds"] > 0 else float("inf")
    return (f"wrote {written['path']}: {written['frames']} frames, {written['width']}x"
            f"{written['height']} at {written['fps']:g} fps ({written['seconds']:.1f} s, "
            f"{rate:.0f} frames/s)")


if __name__ == "__main__":
    sys.exit(main())
