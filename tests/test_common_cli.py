"""common.cli: a checkpoint named epoch=0015-... is a path, not an option."""

import pytest

from diffpour.common.cli import CommandLineError, parse_path_and_options


def test_an_existing_file_with_an_equals_sign_is_the_path(tmp_path):
    ckpt = tmp_path / "epoch=0015-train_loss=0.0003.ckpt"
    ckpt.write_bytes(b"")
    path, opts, _ = parse_path_and_options([str(ckpt), "shift=0.05"], ["shift"])
    assert path == str(ckpt) and opts == {"shift": "0.05"}
    with pytest.raises(CommandLineError, match=r"give one input path, found 0"):
        parse_path_and_options([str(tmp_path / "epoch=1.ckpt")], ["shift"])
