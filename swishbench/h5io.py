"""HDF5 helpers shared by the artifacts: deterministic writes, atomic commits, checked opens."""

from __future__ import annotations

import os
from pathlib import Path

import h5py


def dataset(group: h5py.Group, name: str, data=None, shape=None, dtype=None, chunk_rows: int = 0, unit: str = ""):
    """A dataset without timestamps (identical content gives identical bytes); with
    ``chunk_rows``, chunked along axis 0 (uncompressed: gzip saved only 13-25 % on bake
    data and, single-threaded, took 35 of the 170 s of a 2048-pose GPU bake)."""
    kwargs = dict(track_times=False)
    if chunk_rows:
        full = shape if shape is not None else data.shape
        kwargs.update(chunks=(chunk_rows,) + tuple(full[1:]))
    ds = group.create_dataset(name, data=data, shape=shape, dtype=dtype, **kwargs)
    if unit:
        ds.attrs["unit"] = unit
    return ds


def group(f: h5py.File, name: str) -> h5py.Group:
    """A group without timestamps."""
    if name in f:
        return f[name]
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    h5py.h5g.create(f.id, name.encode(), gcpl=gcpl)
    return f[name]


def commit(tmp: Path, final: Path) -> None:
    """Make a fully written temporary file durable, then rename it into place (atomic)."""
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)


def open_checked(path: str | Path, fmt: str, version: int | tuple[int, ...], error: type[Exception],
                 what: str) -> h5py.File:
    """Open ``path`` read-only, checking its ``format`` and ``format_version`` attributes
    (``version``: the one version, or the versions, this reader reads)."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such {what} file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise error(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from None
    if f.attrs.get("format") != fmt:
        f.close()
        raise error(f"{path}: not a swishbench {what} file (attribute 'format' != {fmt!r})")
    found = int(f.attrs.get("format_version", -1))
    if found not in versions:
        f.close()
        readable = " or ".join(str(v) for v in versions)
        raise error(f"{path}: {what} format version {found}; this swishbench reads version {readable}")
    return f
