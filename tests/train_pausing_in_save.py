"""train.py, stopped inside its n-th checkpoint write, for the crash tests to kill it there.

    DIFFPOUR_CHECKPOINT_PAUSE=<marker path>:<n> python tests/train_pausing_in_save.py [args]

runs ``python train.py [args]`` (also as torchrun's training script), except that the
process's n-th ``save_checkpoint`` writes part of its temporary file, then the process id
to the marker file, and stops itself (SIGSTOP). Without the variable it is train.py.

The pause wraps the file that ``diffpour.common.checkpoint`` gets from ``atomic_open`` (the
only caller there is ``save_checkpoint``): the library's save path has no test hook.
"""

import contextlib
import os
import runpy
import signal
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).resolve()
PAUSE_ENV = "DIFFPOUR_CHECKPOINT_PAUSE"


class PausingWriter:
    """A file that, after its first write, flushes it, writes the marker and stops."""

    def __init__(self, file, marker: Path):
        self._file = file
        self._marker = marker

    def write(self, data) -> int:
        written = self._file.write(data)
        if self._marker is not None:
            self._file.flush()
            self._marker.write_text(str(os.getpid()))
            self._marker = None
            # The crash test kills the stopped process; SIGCONT would let the save finish.
            os.kill(os.getpid(), signal.SIGSTOP)
        return written

    def flush(self) -> None:
        self._file.flush()


def pause_in_save(marker: Path, nth: int) -> None:
    """Make the ``nth`` checkpoint save of this process pause (see the module docstring)."""
    from diffpour.common import checkpoint

    real_atomic_open = checkpoint.atomic_open
    saves = 0

    @contextlib.contextmanager
    def atomic_open(*args, **kwargs):
        nonlocal saves
        saves += 1
        with real_atomic_open(*args, **kwargs) as f:
            yield PausingWriter(f, marker) if saves == nth else f

    checkpoint.atomic_open = atomic_open


def main() -> None:
    spec = os.environ.get(PAUSE_ENV)
    if spec:
        marker, _, nth = spec.rpartition(":")
        if not marker or not nth.isdigit():
            raise SystemExit(f"{PAUSE_ENV}={spec!r}: expected '<marker path>:<n-th save>'")
        pause_in_save(Path(marker), int(nth))
    train_py = str(REPO / "train.py")
    sys.argv[0] = train_py
    sys.path[0] = str(REPO)  # as for `python train.py`
    runpy.run_path(train_py, run_name="__main__")


if __name__ == "__main__":
    main()
