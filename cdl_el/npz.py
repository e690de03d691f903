"""Byte-reproducible ``.npz`` files.

``numpy.savez`` stamps every member with the current time, so two identical runs give
different files. Here every member gets the same fixed timestamp: the same arrays give
the same bytes, which makes "same config and seed, bit-identical outputs" checkable with
a file hash.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


#: zlib level of compressed files: level 1 takes a third of the default's (6) time for
#: files a few percent larger (measured on a paper run's trajectory: 1.1 s -> 0.3 s).
COMPRESS_LEVEL = 1


#: Files of at most this many bytes of arrays are built in memory and written at once: a
#: ZIP member's header is written, then sought back to and rewritten, and for a learned
#: model's fifteen small members those file operations are a third of the time (a run of
#: 1000 agents writes 1000 such files). Larger ones stream to the file.
IN_MEMORY_BYTES = 1 << 20


def write_npz(path: str | Path | BinaryIO, arrays: Mapping[str, object],
              compress: bool = False) -> None:
    """Write ``arrays`` as a ``.npz`` readable by :func:`numpy.load` (no pickles), to a path
    or a seekable binary file object (the same bytes either way). A file of more than
    :data:`IN_MEMORY_BYTES` that fails midway (an object array) is left partly written: the
    run directory is built under a temporary name for that reason."""
    values = {name: np.asanyarray(value) for name, value in arrays.items()}
    if not hasattr(path, "write") and sum(v.nbytes for v in values.values()) <= IN_MEMORY_BYTES:
        buffer = io.BytesIO()
        write_npz(buffer, values, compress)
        Path(path).write_bytes(buffer.getvalue())
        return
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method,
                         compresslevel=COMPRESS_LEVEL if compress else None) as zf:
        for name, value in values.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.compress_type = method
            if compress:  # the member's own level (ZipFile's applies only to writestr/write)
                attr = "compress_level" if hasattr(info, "compress_level") else "_compresslevel"
                setattr(info, attr, COMPRESS_LEVEL)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, value, allow_pickle=False)
