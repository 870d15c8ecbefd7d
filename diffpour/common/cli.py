"""The ``python -m diffpour.<module> PATH key=value ...`` commands: parsing and exit codes.

Every such command prints its docstring for ``-h``, refuses an unknown key naming the known
ones, and turns a mistake (a ValueError, a missing file, a missing key) into one line on
stderr and exit code 2, so that a script calling it can tell a bad request from a crash.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence


class CommandLineError(ValueError):
    """A command line without exactly one input path, or with an option the command lacks."""


def parse_path_and_options(
    argv: Sequence[str], options: Sequence[str], prefix: str | None = None
) -> tuple[str, dict[str, str], dict[str, str]]:
    """``PATH key=value ...`` into the path, the options and the ``<prefix>.<name>=value``
    entries (name -> value). An argument naming an existing file or directory is the path
    even if it holds a '=' (checkpoints are named ``epoch=0015-...``)."""
    is_path = {a: "=" not in a or os.path.exists(a) for a in argv}
    paths = [a for a in argv if is_path[a]]
    if len(paths) != 1:
        raise CommandLineError(f"give one input path, found {len(paths)}: {paths}")
    given: dict[str, str] = {}
    prefixed: dict[str, str] = {}
    for arg in argv:
        if is_path[arg]:
            continue
        key, value = arg.split("=", 1)
        if prefix and key.startswith(prefix + ".") and len(key) > len(prefix) + 1:
            prefixed[key[len(prefix) + 1:]] = value
        elif key in options:
            given[key] = value
        else:
            known = [*options, f"{prefix}.<name>"] if prefix else list(options)
            raise CommandLineError(f"unknown option {key!r}; options: {', '.join(known)}")
    return paths[0], given, prefixed


def run_command(name: str, doc: str | None, argv: Sequence[str] | None,
                body: Callable[[list[str]], str]) -> int:
    """Runs ``body(argv)`` and prints the summary it returns; the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or any(a in ("-h", "--help") for a in argv):
        print((doc or name).strip())
        return 0 if argv else 2
    try:
        summary = body(argv)
    except (FileNotFoundError, ValueError, KeyError) as err:  # bad input, named by its message
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"{name}: error: {message}", file=sys.stderr)
        return 2
    print(summary)
    return 0
