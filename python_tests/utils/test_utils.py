"""mode.utils: atomic writes keep the old file on failure; progress bars throttle off a terminal;
config validation names the field."""

import os
import stat
from dataclasses import dataclass

import pytest

from mode.utils.atomic import atomic_write
from mode.utils.progress import progress_bar
from mode.utils.validation import DictConfig, check_finite_numbers, check_ints


def test_atomic_write_replaces_the_file_with_umask_permissions(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    old_mask = os.umask(0o027)
    try:
        # A writer that creates a 0600 file, as safetensors does.
        atomic_write(target, lambda p: (p.write_text("new"), os.chmod(p, 0o600)))
    finally:
        os.umask(old_mask)
    assert target.read_text() == "new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")

    def half_then_fail(p):
        p.write_text("half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


def test_progress_bar_throttles_when_not_on_a_terminal(capsys):
    bar = progress_bar(10, "train", initial=3)      # pytest captures stderr: not a tty
    assert (bar.total, bar.n, bar.desc, bar.mininterval) == (10, 3, "train", 30.0)
    bar.close()


@dataclass
class Probe(DictConfig):
    n: int = 1
    lr: float = 0.1


def test_validation_names_the_field_and_refuses_unknown_keys():
    with pytest.raises(ValueError, match=r"Probe.n=0: must be a positive integer"):
        check_ints(Probe(n=0), ("n",))
    with pytest.raises(ValueError, match=r"Probe.n=True"):
        check_ints(Probe(n=True), ("n",))
    with pytest.raises(ValueError, match=r"Probe.lr=nan: must be a finite number"):
        check_finite_numbers(Probe(lr=float("nan")), ("lr",))
    p = Probe(lr=2)
    check_finite_numbers(p, ("lr",))
    assert isinstance(p.lr, float)
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['m'\]"):
        Probe.from_dict({"n": 2, "m": 3})
    assert Probe.from_dict({"n": 2}).to_dict() == {"n": 2, "lr": 0.1}
