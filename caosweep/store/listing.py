"""An ``h5dump -H`` style listing of a results file (the schema as generic tools see it).

:func:`h5dump_listing` walks the file with h5py and writes, in h5dump's notation, every group
and dataset with its datatype and dataspace, the ``units`` (and ``long_name``) of each dataset,
the dimension scales (a scale's ``NAME``; the scales attached to each dimension of a dataset,
with its label) and the names of the other attributes.  It is condensed (one line per dataset:
datatype, then dataspace as ``( current ) / ( maximum )``; attribute datatypes left out), where
``h5dump -H FILE`` prints the same information in full.  ``docs/ARCHITECTURE.md`` shows the
listing of the tutorial's sweep; ``tests/test_tutorial.py`` checks that it is still what the
code writes.
"""

from __future__ import annotations

import h5py
import numpy as np

from caosweep.store.hdf5 import open_read

#: Lines longer than this are continued on the next line.
WIDTH = 96

#: Attributes shown through the dimension-scale notation instead of by name.
_SCALE_ATTRS = ("CLASS", "NAME", "REFERENCE_LIST", "DIMENSION_LIST", "DIMENSION_LABELS",
                "_Netcdf4Dimid")


def _datatype(dt: np.dtype) -> str:
    if h5py.check_string_dtype(dt) is not None:
        info = h5py.check_string_dtype(dt)
        length = "H5T_VARIABLE" if info.length is None else str(info.length)
        return f"H5T_STRING {{ {length}, {info.encoding.upper()} }}"
    if dt.kind == "b" or h5py.check_enum_dtype(dt) is not None:
        return "H5T_ENUM { FALSE 0, TRUE 1 }" if dt.kind == "b" else "H5T_ENUM"
    order = "BE" if dt.byteorder == ">" else "LE"
    if dt.kind == "f":
        return f"H5T_IEEE_F{dt.itemsize * 8}{order}"
    if dt.kind in "iu":
        return f"H5T_STD_{'I' if dt.kind == 'i' else 'U'}{dt.itemsize * 8}{order}"
    return str(dt)


def _dataspace(ds: h5py.Dataset) -> str:
    if ds.shape == ():
        return "SCALAR"
    cur = ", ".join(str(n) for n in ds.shape)
    mx = ", ".join("H5S_UNLIMITED" if m is None else str(m) for m in ds.maxshape)
    return f"( {cur} ) / ( {mx} )"


def _text(value) -> str:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
        return ", ".join(v.decode() if isinstance(v, bytes) else str(v) for v in value)
    return str(value)


def _dimensions(f: h5py.File, ds: h5py.Dataset) -> list[str]:
    """One entry per dimension: its label and the paths of its attached scales."""
    out = []
    has_any = False
    for dim in ds.dims:
        scales = [f[s.name].name for s in dim.values()] if len(dim) else []
        label = dim.label or ""
        has_any = has_any or bool(scales) or bool(label)
        out.append(f"{label or '-'}: {' '.join(scales) or '-'}")
    return out if has_any else []


def _dataset_line(f: h5py.File, name: str, ds: h5py.Dataset, indent: str) -> list[str]:
    parts = [f"{_datatype(ds.dtype)} {_dataspace(ds)}"]
    a = ds.attrs
    if "units" in a:
        parts.append(f'units "{_text(a["units"])}"')
    if h5py.h5ds.is_scale(ds.id):
        parts.append(f'DIMENSION_SCALE "{_text(a.get("NAME", ""))}"')
    others = [k for k in a if k not in _SCALE_ATTRS and k != "units"]
    if others:
        parts.append("ATTRIBUTES " + " ".join(others))
    lines = _wrap(f'DATASET "{name}" {{ ' + "; ".join(parts) + " }", indent)
    dims = _dimensions(f, ds)
    if dims:
        lines += _wrap("DIMENSIONS { " + "; ".join(dims) + " }", indent + "   ")
    return lines


def _wrap(text: str, indent: str, sep: str = "; ") -> list[str]:
    """``text`` at ``indent``, broken after a ``sep`` when longer than :data:`WIDTH`;
    continued lines are indented six more spaces."""
    pieces = text.split(sep)
    lines = [indent + pieces[0]]
    for piece in pieces[1:]:
        if len(lines[-1]) + len(sep) + len(piece) <= WIDTH:
            lines[-1] += sep + piece
        else:
            lines[-1] += sep.rstrip()
            lines.append(indent + "      " + piece)
    return lines


def _group(f: h5py.File, g: h5py.Group, name: str, indent: str) -> list[str]:
    lines = [f'{indent}GROUP "{name}" {{']
    inner = indent + "   "
    if len(g.attrs):
        lines += _wrap("ATTRIBUTES " + ", ".join(sorted(g.attrs)), inner, ", ")
    for key in sorted(g):
        obj = g.get(key)
        if isinstance(obj, h5py.Group):
            lines += _group(f, obj, key, inner)
        elif isinstance(obj, h5py.Dataset):
            lines += _dataset_line(f, key, obj, inner)
    lines.append(f"{indent}}}")
    return lines


def h5dump_listing(path, title: str | None = None) -> str:
    """The condensed ``h5dump -H`` style listing of an HDF5 file.

    Parameters
    ----------
    path : path-like
        The file.
    title : str, optional
        Name shown in the first line (default: the file name).

    Returns
    -------
    str
        The listing, one line per group, dataset and dimension list, ending in a newline.
    """
    from pathlib import Path

    path = Path(path)
    with open_read(path) as f:
        lines = [f'HDF5 "{title or path.name}" {{'] + _group(f, f, "/", "") + ["}"]
    return "\n".join(lines) + "\n"
