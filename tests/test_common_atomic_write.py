"""Atomic writes: the target holds the old or the new content, never a part of it."""

import json

import pytest

from diffpour.common.atomic_write import atomic_open, atomic_write_json, atomic_write_text
from diffpour.common.checkpoint import remove_stale_tmp_files


def test_text_and_json_replace_the_target(tmp_path):
    path = tmp_path / "sub" / "config.yaml"
    assert atomic_write_text(path, "a: 1\n") == path
    assert path.read_text() == "a: 1\n"
    atomic_write_text(path, "a: 2\n")
    assert path.read_text() == "a: 2\n"
    log = tmp_path / "eval_log.json"
    atomic_write_json(log, {"x": [1, 2]})
    assert log.read_text() == json.dumps({"x": [1, 2]}, indent=2)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["config.yaml", "eval_log.json", "sub"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "events.json"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="stop"):
        with atomic_open(path, "w") as f:
            f.write("half of the new")
            raise RuntimeError("stop")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["events.json"]


def test_a_killed_writer_leaves_a_temporary_that_the_cleanup_finds(tmp_path):
    path = tmp_path / "latest.ckpt"
    with atomic_open(path, "wb") as f:
        f.write(b"payload")
        leftover = [p for p in tmp_path.iterdir() if p.name != "latest.ckpt"]
    assert path.read_bytes() == b"payload"
    assert len(leftover) == 1 and leftover[0].name.startswith(".latest.ckpt.")
    leftover[0].write_bytes(b"torn")  # as if the process had died before the rename
    assert remove_stale_tmp_files(tmp_path) == leftover
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(path, "a"):
            pass
