"""Fast PLY reading and writing (binary little/big endian and ASCII).

* ``read_header(path)`` parses only the header (cheap) and ``check_body_size`` compares the declared
  element counts with the bytes on disk, so truncated uploads are rejected before any parsing.
* ``read_vertices(path)`` returns a ``PlyVertices`` with ``xyz`` (N, 3) float32, ``rgb`` (N, 3) uint8 or
  None and every other vertex property in ``props``. Binary bodies are read from the path on disk with
  one ``np.fromfile`` into a record array (dtype built from the header) and xyz / rgb are zero-copy
  strided views of it (a converting copy only for double or big-endian coordinates). We measured
  plyfile's memory-mapped reader at ~3x numpy.fromfile here (page faults plus field copies), so plyfile
  is only the fallback for files whose vertices follow list elements. ASCII bodies are parsed with
  pandas' C tokenizer.
* ``write_ply(path, xyz, rgb, ...)`` writes binary (LE/BE) or ASCII PLY, with ``comment`` lines such as
  ``width 1920`` / ``height 1200`` that mark an organized (row-major W*H) cloud.

Every malformed input raises ``ScanFormatError(field="cloud")`` with a message naming the problem.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.adapters.errors import ScanFormatError

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}  # fmt: skip
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
MAX_HEADER_BYTES = 1 << 20


@dataclass(frozen=True)
class PlyProperty:
    name: str
    dtype: str  # numpy kind+size, e.g. "f4"; for lists: the item type
    list_count: str | None = None  # numpy type of the list length, None for scalars


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[PlyProperty, ...]

    def row_bytes(self) -> int | None:
        """Bytes per row in a binary body, None when the element has list properties."""
        if any(p.list_count for p in self.properties):
            return None
        return sum(np.dtype(p.dtype).itemsize for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    fmt: str  # one of "ascii", "binary_little_endian", "binary_big_endian"
    elements: tuple[PlyElement, ...]
    comments: tuple[str, ...]
    obj_info: tuple[str, ...]
    header_bytes: int

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)

    @property
    def n_vertices(self) -> int:
        v = self.element("vertex")
        return v.count if v else 0

    def int_comment(self, key: str) -> int | None:
        """Value of a ``comment KEY N`` or ``obj_info KEY N`` line (e.g. width/height), else None."""
        for line in (*self.comments, *self.obj_info):
            parts = line.replace("=", " ").replace(":", " ").split()
            if len(parts) >= 2 and parts[0].lower() == key:
                try:
                    return int(parts[1])
                except ValueError:
                    return None
        return None


def _err(msg: str) -> ScanFormatError:
    return ScanFormatError(f"cloud: {msg}", field="cloud")


def read_header(path: str | os.PathLike[str]) -> PlyHeader:
    """Parse the header of the PLY file at ``path``; raise ScanFormatError(field="cloud") if malformed."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(MAX_HEADER_BYTES)
    except OSError as exc:
        raise _err(f"cannot read {path}: {exc.strerror}") from exc
    if not head.startswith(b"ply"):
        raise _err("not a PLY file (missing 'ply' magic line)")
    end = head.find(b"end_header")
    if end < 0:
        raise _err("PLY header has no end_header line (truncated or not a PLY file)")
    nl = head.find(b"\n", end)
    if nl < 0:
        raise _err("PLY header ends without a newline after end_header")
    header_bytes = nl + 1
    try:
        text = head[:end].decode("ascii")
    except UnicodeDecodeError as exc:
        raise _err("PLY header contains non-ASCII bytes") from exc
    fmt: str | None = None
    elements: list[PlyElement] = []
    props: list[PlyProperty] = []
    comments: list[str] = []
    obj_info: list[str] = []
    cur: tuple[str, int] | None = None

    def close() -> None:
        if cur is not None:
            elements.append(PlyElement(cur[0], cur[1], tuple(props)))

    for lineno, raw in enumerate(text.splitlines()[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        parts = line.split()
        key = parts[0]
        if key == "format":
            if len(parts) < 3 or parts[1] not in _FORMATS:
                raise _err(f"PLY header line {lineno}: unsupported format {' '.join(parts[1:])!r}")
            fmt = parts[1]
        elif key == "comment":
            comments.append(line[len("comment") :].strip())
        elif key == "obj_info":
            obj_info.append(line[len("obj_info") :].strip())
        elif key == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise _err(f"PLY header line {lineno}: bad element line {line!r}")
            close()
            cur = (parts[1], int(parts[2]))
            props = []
        elif key == "property":
            if cur is None:
                raise _err(f"PLY header line {lineno}: property before any element")
            if len(parts) == 5 and parts[1] == "list":
                if parts[2] not in _TYPES or parts[3] not in _TYPES:
                    raise _err(f"PLY header line {lineno}: unknown list type in {line!r}")
                props.append(PlyProperty(parts[4], _TYPES[parts[3]], _TYPES[parts[2]]))
            elif len(parts) == 3 and parts[1] in _TYPES:
                props.append(PlyProperty(parts[2], _TYPES[parts[1]]))
            else:
                raise _err(f"PLY header line {lineno}: bad property line {line!r}")
        else:
            raise _err(f"PLY header line {lineno}: unknown keyword {key!r}")
    close()
    if fmt is None:
        raise _err("PLY header has no format line")
    return PlyHeader(fmt, tuple(elements), tuple(comments), tuple(obj_info), header_bytes)


def check_body_size(path: str | os.PathLike[str], header: PlyHeader) -> None:
    """Raise ScanFormatError when the body is shorter than the header declares (truncated upload)."""
    size = os.path.getsize(path)
    body = size - header.header_bytes
    v = header.element("vertex")
    if v is None:
        raise _err("PLY file has no vertex element")
    names = {p.name for p in v.properties}
    missing = {"x", "y", "z"} - names
    if missing:
        raise _err(f"PLY vertex element lacks properties {sorted(missing)}")
    if header.fmt == "ascii":
        with open(path, "rb") as fh:
            fh.seek(header.header_bytes)
            n_lines = 0
            last = b"\n"
            while chunk := fh.read(1 << 24):
                n_lines += chunk.count(b"\n")
                last = chunk[-1:]
            if last != b"\n":
                n_lines += 1
        # vertices come first in every writer we know; only lines before them would be other elements
        need = sum(e.count for e in header.elements[: header.elements.index(v) + 1])
        if n_lines < need:
            raise _err(f"PLY header declares {v.count} vertices but the ASCII body has only {n_lines} lines")
        return
    need_bytes = 0
    for e in header.elements:
        rb = e.row_bytes()
        if rb is None:
            break  # list elements (faces): sizes unknown without parsing; vertices precede them
        need_bytes += rb * e.count
        if e is v:
            break
    rb = v.row_bytes()
    if rb is None:
        raise _err("PLY vertex element has list properties (not supported)")
    if body < need_bytes:
        have = max(body - (need_bytes - rb * v.count), 0) // rb
        raise _err(f"PLY header declares {v.count} vertices but file has bytes for {have}")


@dataclass
class PlyVertices:
    """Vertices of a PLY file. xyz (N, 3) float32 in the file's units; rgb (N, 3) uint8 or None."""

    xyz: np.ndarray
    rgb: np.ndarray | None
    props: dict[str, np.ndarray] = field(default_factory=dict)
    header: PlyHeader | None = None


def _field_view(rec: np.ndarray, keys: tuple[str, ...]) -> np.ndarray | None:
    """(N, k) strided view of k adjacent same-typed fields of an in-memory record array, else None."""
    dt = rec.dtype
    if dt.fields is None or any(k not in dt.fields for k in keys):
        return None
    f = [dt.fields[k] for k in keys]
    t = f[0][0]
    if any(x[0] != t or x[1] != f[0][1] + i * t.itemsize for i, x in enumerate(f)) or rec.ndim != 1:
        return None
    if not rec.flags.c_contiguous or rec.shape[0] == 0:
        return None  # no records: there is no buffer to offset into (the caller stacks empty columns)
    return np.ndarray(
        (rec.shape[0], len(keys)), dtype=t, buffer=rec, offset=f[0][1], strides=(dt.itemsize, t.itemsize)
    )


def _rgb_from_records(rec: np.ndarray, trio: tuple[str, str, str]) -> np.ndarray:
    """(N, 3) uint8 colours: a view when they are adjacent uchar fields, else converted."""
    view = _field_view(rec, trio)
    if view is not None and view.dtype == np.uint8:
        return view
    cols = [np.asarray(rec[k]) for k in trio]
    if cols[0].dtype.kind == "f":
        scale = 255.0 if max(float(np.nanmax(c)) if c.size else 0.0 for c in cols) <= 1.0 else 1.0
        return np.stack([np.clip(np.nan_to_num(c) * scale, 0, 255) for c in cols], axis=1).astype(np.uint8)
    return np.stack([np.clip(c, 0, 255) for c in cols], axis=1).astype(np.uint8)


def _read_binary_vertices(path: str | os.PathLike[str], header: PlyHeader) -> np.ndarray:
    """Vertex records of a binary PLY: one ``np.fromfile`` read when the vertices' offset is known
    (vertex element first or after fixed-size elements), else plyfile's parser."""
    order = "<" if header.fmt == "binary_little_endian" else ">"
    offset = header.header_bytes
    v = header.element("vertex")
    assert v is not None
    for e in header.elements:
        if e is v:
            break
        rb = e.row_bytes()
        if rb is None:
            offset = -1
            break
        offset += rb * e.count
    if offset >= 0 and v.row_bytes() is not None:
        dt = np.dtype([(p.name, order + p.dtype) for p in v.properties])
        rec = np.fromfile(path, dtype=dt, count=v.count, offset=offset)
        if rec.shape[0] != v.count:
            raise _err(f"PLY header declares {v.count} vertices but file has bytes for {rec.shape[0]}")
        return rec
    import plyfile

    try:
        data = plyfile.PlyData.read(str(path), mmap=False)
        return np.asarray(data["vertex"].data)
    except Exception as exc:  # plyfile raises several types for malformed bodies
        raise _err(f"PLY body cannot be parsed: {exc}") from exc


def read_vertices(path: str | os.PathLike[str], *, header: PlyHeader | None = None) -> PlyVertices:
    """Read the vertex element of a PLY file (validated first; see module docstring)."""
    header = header or read_header(path)
    check_body_size(path, header)
    v = header.element("vertex")
    assert v is not None
    if header.fmt == "ascii":
        rec = _read_ascii_vertices(path, header)
    else:
        rec = _read_binary_vertices(path, header)
    rec_names = rec.dtype.names or ()
    xyz = _field_view(rec, ("x", "y", "z"))
    if xyz is None:
        xyz = np.stack([np.asarray(rec[k], dtype=np.float32) for k in ("x", "y", "z")], axis=1)
    elif xyz.dtype != np.float32:
        xyz = xyz.astype(np.float32)  # double or big-endian coordinates: one converting copy
    names = rec_names
    rgb = None
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in names for k in trio):
            rgb = _rgb_from_records(rec, trio)
            break
    props = {
        k: np.asarray(rec[k])
        for k in names
        if k not in ("x", "y", "z", "red", "green", "blue", "r", "g", "b")
    }
    return PlyVertices(xyz=xyz, rgb=rgb, props=props, header=header)


def _read_ascii_vertices(path: str | os.PathLike[str], header: PlyHeader) -> np.ndarray:
    import pandas as pd

    v = header.element("vertex")
    assert v is not None
    if any(p.list_count for p in v.properties):
        raise _err("PLY vertex element has list properties (not supported)")
    skip_rows = sum(e.count for e in header.elements[: header.elements.index(v)])
    with open(path, "rb") as fh:
        fh.seek(header.header_bytes)
        for _ in range(skip_rows):
            fh.readline()
        try:
            df = pd.read_csv(
                fh, sep=r"\s+", header=None, nrows=v.count, engine="c",
                names=[p.name for p in v.properties], dtype=np.float64,
            )  # fmt: skip
        except (ValueError, pd.errors.ParserError) as exc:
            raise _err(f"PLY ASCII body cannot be parsed: {exc}") from exc
    if len(df) < v.count:
        raise _err(f"PLY header declares {v.count} vertices but the ASCII body has only {len(df)} rows")
    int_cols = [p.name for p in v.properties if not p.dtype.startswith("f")]
    if int_cols and df[int_cols].isna().any().any():
        raise _err("PLY ASCII body has rows with too few values")
    rec = np.empty(v.count, dtype=[(p.name, p.dtype) for p in v.properties])
    for p in v.properties:
        rec[p.name] = df[p.name].to_numpy()
    return rec


def write_ply(
    path: str | os.PathLike[str],
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    *,
    binary: bool = True,
    big_endian: bool = False,
    comments: Sequence[str] = (),
    extra_props: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write points (N, 3) float32 (+ rgb (N, 3) uint8, + extra per-point properties) as a PLY file.

    ``comments`` become ``comment`` lines; pass ``("width W", "height H")`` for an organized cloud
    (N = W*H rows in row-major order, NaN for missing pixels).
    """
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    n = xyz.shape[0]
    order = ">" if (binary and big_endian) else "<"
    fields: list[tuple[str, str]] = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    cols: dict[str, np.ndarray] = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    if rgb is not None:
        rgb = np.asarray(rgb).reshape(-1, 3)
        if rgb.shape[0] != n:
            raise ValueError(f"rgb has {rgb.shape[0]} rows for {n} points")
        for i, k in enumerate(("red", "green", "blue")):
            fields.append((k, "u1"))
            cols[k] = rgb[:, i].astype(np.uint8)
    for k, arr in (extra_props or {}).items():
        arr = np.asarray(arr).reshape(-1)
        if arr.shape[0] != n:
            raise ValueError(f"extra property {k!r} has {arr.shape[0]} values for {n} points")
        code = arr.dtype.kind + str(arr.dtype.itemsize)
        if code not in _NP_TO_PLY:
            code = "f8" if arr.dtype.kind == "f" else "i4"
            arr = arr.astype(code)
        fields.append((k, code))
        cols[k] = arr
    fmt = ("binary_big_endian" if big_endian else "binary_little_endian") if binary else "ascii"
    lines = ["ply", f"format {fmt} 1.0", *[f"comment {c}" for c in comments], f"element vertex {n}"]
    lines += [f"property {_NP_TO_PLY[t]} {k}" for k, t in fields]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    rec = np.empty(n, dtype=[(k, order + t) for k, t in fields])
    for k, _ in fields:
        rec[k] = cols[k]
    path = Path(path)
    with open(path, "wb") as fh:
        fh.write(header)
        if binary:
            rec.tofile(fh)
        else:
            fmts = ["%.9g" if t.startswith("f") else "%d" for _, t in fields]
            np.savetxt(fh, rec, fmt=fmts, delimiter=" ")
    return path
