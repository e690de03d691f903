"""Byte-reproducible ``.npz`` files: the same arrays give the same bytes whether the file is
built in memory (small files) or streamed to disk (large ones), stored or deflated, and
``numpy.load`` reads back the arrays written."""

from __future__ import annotations

import io

import numpy as np
import pytest

from cdl_el import npz


def _arrays() -> dict[str, object]:
    rng = np.random.default_rng(3)
    return {"centers": rng.normal(size=(256, 4)), "weights": rng.normal(size=(256, 2)),
            "eta": np.full(4, 0.8), "robot": np.array("paper_robot_1"), "agent": np.array(3),
            "window": (200.0, 300.0), "empty": np.zeros((0, 2))}


@pytest.mark.parametrize("compress", [False, True])
def test_in_memory_and_streamed_files_are_the_same_bytes(compress, tmp_path, monkeypatch):
    """A small file (built in memory), the same file streamed (the in-memory limit set to 0)
    and the bytes written to a file object are identical; a second write of the same
    arrays gives the same bytes; every array reads back equal, with its dtype."""
    arrays = _arrays()
    npz.write_npz(tmp_path / "memory.npz", arrays, compress)
    npz.write_npz(tmp_path / "again.npz", arrays, compress)
    buffer = io.BytesIO()
    npz.write_npz(buffer, arrays, compress)
    monkeypatch.setattr(npz, "IN_MEMORY_BYTES", 0)
    npz.write_npz(tmp_path / "streamed.npz", arrays, compress)
    memory = (tmp_path / "memory.npz").read_bytes()
    assert memory == (tmp_path / "again.npz").read_bytes()
    assert memory == (tmp_path / "streamed.npz").read_bytes() == buffer.getvalue()
    with np.load(tmp_path / "memory.npz") as f:
        assert set(f.files) == set(arrays)
        for name, value in arrays.items():
            expected = np.asarray(value)
            assert f[name].dtype == expected.dtype
            np.testing.assert_array_equal(f[name], expected)


def test_an_object_array_is_refused_and_nothing_is_written(tmp_path):
    """Pickles are not written: an object array raises, in memory before any file exists."""
    with pytest.raises(ValueError):
        npz.write_npz(tmp_path / "bad.npz", {"x": np.array([{"a": 1}], dtype=object)})
    assert not (tmp_path / "bad.npz").exists()
