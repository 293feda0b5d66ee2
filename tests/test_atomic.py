"""pipeline.core.atomic: a failed write (an exception in the writer, a full disk) leaves the old
target byte-identical and no temporary file; real EXR, torch, PNG and JSON writes read back;
new files get the usual permissions, existing ones keep theirs."""
from __future__ import annotations

import errno
import json
import os
import stat

import numpy as np
import pytest

from pipeline.core import atomic
from pipeline.core.errors import InputError


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def old_target(tmp_path):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old content \x00\x01")
    return target


def _only(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_writer_that_raises_midway_leaves_the_old_target_and_no_temp_file(old_target):
    before = old_target.read_bytes()
    with pytest.raises(RuntimeError, match="midway"):
        with atomic.atomic_path(old_target) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half of the new ")
            raise RuntimeError("midway")
    assert old_target.read_bytes() == before
    assert _only(old_target.parent) == ["data.bin"]


def test_a_full_disk_leaves_the_old_target_and_no_temp_file(old_target, monkeypatch):
    before = old_target.read_bytes()

    def full_disk(self, data):  # what a write on a full file system raises, after a partial write
        with open(self, "wb") as f:
            f.write(data[:3])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))

    monkeypatch.setattr(type(old_target), "write_bytes", full_disk)
    with pytest.raises(InputError, match=f"^{old_target}: cannot be written: disk full"):  # one line naming the file
        atomic.write_json_atomic(old_target, {"a": list(range(100))})
    monkeypatch.undo()
    assert old_target.read_bytes() == before
    assert _only(old_target.parent) == ["data.bin"]


def test_a_failing_torch_save_and_a_failing_image_leave_no_temp_file(old_target, monkeypatch):
    import torch

    before = old_target.read_bytes()

    def no_space(obj, f, *args, **kwargs):
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", no_space)
    with pytest.raises(InputError, match="disk full"):
        atomic.torch_save_atomic({"x": 1}, old_target)
    assert old_target.read_bytes() == before and _only(old_target.parent) == ["data.bin"]
    with pytest.raises(ValueError, match="no image format"):
        atomic.save_image_atomic(old_target.with_suffix(".nope"), np.zeros((2, 2, 3), np.uint8))
    assert _only(old_target.parent) == ["data.bin"]


def test_keyboard_interrupt_also_removes_the_temp_file(old_target):
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(old_target) as tmp:
            tmp.write_bytes(b"new")
            raise KeyboardInterrupt
    assert _only(old_target.parent) == ["data.bin"]


def test_json_text_and_bytes_read_back_with_the_usual_permissions(tmp_path, umask_022):
    p = atomic.write_json_atomic(tmp_path / "sub" / "a.json", {"b": 1, "a": tmp_path})
    assert json.loads(p.read_text()) == {"a": str(tmp_path), "b": 1}
    assert p.read_text().index('"a"') < p.read_text().index('"b"')  # sorted keys by default
    assert _mode(p) == 0o644
    t = atomic.write_text_atomic(tmp_path / "a.txt", "héllo\n", durable=False)
    assert t.read_bytes() == "héllo\n".encode("utf-8") and _mode(t) == 0o644
    os.chmod(t, 0o600)  # an existing target keeps its permissions
    atomic.write_bytes_atomic(t, b"again")
    assert t.read_bytes() == b"again" and _mode(t) == 0o600
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.txt", "sub"]


def test_write_job_json_keeps_the_job_file_format(tmp_path):
    from pipeline.workspace import job

    p = tmp_path / "status.json"
    job.write_job_json(p, {"z": np.float32(0.5), "a": np.arange(2), "p": tmp_path}, durable=False)
    assert p.read_text() == json.dumps({"z": 0.5, "a": [0, 1], "p": str(tmp_path)}, indent=1)
    assert _only(tmp_path) == ["status.json"]


def test_a_real_torch_save_reads_back(tmp_path, umask_022):
    import torch

    state = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3), "step": 7}
    p = atomic.torch_save_atomic(state, tmp_path / "ckpt.pt")
    back = torch.load(p, weights_only=True)
    assert back["step"] == 7 and torch.equal(back["w"], state["w"])
    assert _mode(p) == 0o644 and _only(tmp_path) == ["ckpt.pt"]


def test_a_real_exr_write_reads_back(tmp_path, umask_022):
    from pipeline.io.exr import write_channels, _read_file

    beauty = np.linspace(0, 1, 4 * 6, dtype=np.float32).reshape(4, 6)
    strided = np.ones((4, 12), np.float16)[:, ::2]  # a strided view: written as its values
    p = write_channels(tmp_path / "v.exr", {}, {"R": beauty, "G": strided})
    _, channels = _read_file(p)
    assert np.array_equal(channels["R"], beauty)
    assert np.array_equal(channels["G"], np.ones((4, 6), np.float16))
    assert _mode(p) == 0o644 and _only(tmp_path) == ["v.exr"]


def test_a_real_png_reads_back(tmp_path, umask_022):
    from PIL import Image

    img = np.random.default_rng(0).integers(0, 256, (5, 7, 4), dtype=np.uint8)
    p = atomic.save_image_atomic(tmp_path / "x.png", img)
    assert np.array_equal(np.asarray(Image.open(p)), img)
    assert _mode(p) == 0o644 and _only(tmp_path) == ["x.png"]
    q = atomic.save_image_atomic(tmp_path / "y.out", img[..., :3], format="PNG")  # any name, format named
    assert Image.open(q).format == "PNG"
