"""An interrupted write leaves nothing behind: not the output, not a temporary file (atomic_output, the
overlay writer, and the CLI's SIGTERM handling)."""

import os
import signal

import numpy as np
import pytest

from perception.overlay import write_animation
from qsr_kinematics.cli import _terminate_as_interrupt
from qsr_kinematics.outputs import atomic_output


def _frames(n, interrupt_after=None):
    for k in range(n):
        if interrupt_after is not None and k == interrupt_after:
            raise KeyboardInterrupt
        yield np.full((24, 32, 3), 10 * k, np.uint8)


def test_atomic_output_renames_on_success_and_removes_on_interrupt(tmp_path):
    out = tmp_path / "sub" / "a.txt"
    with atomic_output(out) as tmp:
        assert tmp.parent == out.parent and tmp.suffix == ".txt" and tmp != out
        tmp.write_text("done")
    assert out.read_text() == "done" and os.listdir(out.parent) == ["a.txt"]
    assert out.stat().st_mode & 0o777 == 0o666 & ~_umask()
    with pytest.raises(KeyboardInterrupt), atomic_output(tmp_path / "b.txt") as tmp:
        tmp.write_text("half")
        raise KeyboardInterrupt
    assert sorted(os.listdir(tmp_path)) == ["sub"]


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


@pytest.mark.parametrize("suffix", [".gif", ".avi"])
def test_write_animation_interrupted_leaves_no_file(tmp_path, suffix):
    with pytest.raises(KeyboardInterrupt):
        write_animation(_frames(6, interrupt_after=3), tmp_path / f"o{suffix}", fps=4)
    assert os.listdir(tmp_path) == []
    assert write_animation(_frames(5), tmp_path / f"o{suffix}", fps=4) == 5
    assert os.listdir(tmp_path) == [f"o{suffix}"]


def test_sigterm_in_a_command_is_an_interrupt():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt) as info, _terminate_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)  # the handler runs before the next bytecode
    assert info.value.args == (int(signal.SIGTERM),)
    assert signal.getsignal(signal.SIGTERM) is before
