"""Readers for the unorganized point-cloud files people already have: PLY, PCD and text tables.

``read_points(path)`` returns a ``PointTable`` (xyz in mm, optional rgb and per-point leaf labels);
``validate_points(path)`` is the cheap check for uploads; ``sniff_points(path)`` tells the format from
the first bytes (never from the file name).

Formats and their quirks
------------------------
* **PLY** (binary little/big endian, ASCII) through ``service.adapters.ply`` (one ``np.fromfile`` into
  a record array; xyz is a strided view of it). Colours from red/green/blue (or r/g/b, diffuse_*).
  ``ply.read_vertices`` keeps coordinates as float32, so double-precision PLY coordinates lose
  precision beyond ~7 significant digits.
* **PCD** v0.7 and the older v0.6/0.5 files without a VERSION line, as PCL and Open3D write them:
  ``DATA ascii``, ``DATA binary`` (row-major records, little endian) and ``DATA binary_compressed``
  (uint32 compressed size, uint32 raw size, then LZF-compressed *column-major* data: all values of the
  first field, then of the second...; padding fields ``_`` are not stored there). LZF is decoded in
  pure Python (``lzf_decompress``, ~1-2 s per million points). Packed ``rgb`` / ``rgba`` fields (float or uint32 bit patterns, 0x00RRGGBB)
  are unpacked to r, g, b. Fields with COUNT > 1 (histograms...) are read but not offered as columns.
  WIDTH x HEIGHT with HEIGHT > 1 marks an organized cloud (reported by ``validate_points``).
* **Text** (``.txt``, ``.xyz``, ``.csv``, ``.pts``, any name): comma, semicolon (then ``,`` may be the
  decimal mark) or whitespace separated, parsed with pandas' C parser. ``#`` starts a comment. If the
  first row is not numeric its tokens are the column names (a CloudCompare ``//X,Y,Z`` header too;
  names are lower-cased, red/green/blue become r/g/b). A first row holding a single integer followed by
  wider rows is a point count (Leica PTS) and is skipped. Without a header and without ``columns``:
  columns 1-3 are x y z; with >= 6 columns whose 4-6 are all integers in 0..255 those are r g b (for
  ``.pts`` files with >= 7 columns, 5-7 are tried first: x y z intensity r g b); the other columns are
  named ``col4``, ``col5``... (1-based), which ``label_property`` / ``label_from`` may use. No label
  column is guessed in a file without names.

Columns, labels, units
----------------------
* ``columns`` ("x,y,z,r,g,b,class,instance", or a sequence) names the first columns of a *text* file;
  ``_`` or ``-`` skips a column; extra file columns are ignored; more names than columns is an error.
* Labels: ``label_property`` names the property / field / column holding the leaf instance label;
  else the first of ``label``, ``instance``, ``leaf``, ``class`` that exists (exact name, then
  case-insensitive, then with CloudCompare's ``scalar_`` prefix). Labels <= 0 mean "not a leaf".
  ``label_from`` builds labels from a class column (see ``parse_label_from``): ``"class=3:instance"``
  makes the points of class 3 leaves labelled by ``instance``; the labels are made positive by adding
  ``1 - min`` when the smallest selected instance value is <= 0 (TomatoPGT's instances 0, 1 become
  1, 2); every other point gets 0. With several classes (``"class=3,9:instance"``) each class's labels
  follow the previous class's largest one, so per-class instance numbers stay distinct.
  ``"class=3,4"`` (no instance column) makes each listed class value one label (1, 2, ...).
  Float label columns must hold integers (NaN becomes 0).
* Units: ``units`` "mm" or "m"; None detects them: a bounding-box diagonal below 10 file units means
  metres, else millimetres (wrong for a cloud under 1 cm across in mm or over 10 m across in metres).
  ``PointTable.xyz`` is always mm; rows with a non-finite coordinate are dropped (``n_rows`` counts them).

Every malformed input raises ``ScanFormatError`` naming the file's base name (never a full path), with
``field="cloud"``, or ``"columns"`` / ``"label_property"`` / ``"label_from"`` / ``"units"`` when that
argument is at fault (those four are not in ``errors.FIELDS``; see ``PointsArgumentError``).

Speed, 3 M points with rgb + label, measured on the shared 2-core dev box under load (best of 3):
binary PLY 0.07 s and binary PCD 0.09 s (one ``np.fromfile`` into records, then one float64 copy of
xyz; peak ~2.7x the file), PCD binary_compressed 4.0 s (the LZF loop), text 4.5 s (pandas).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.adapters import ply as _ply
from service.adapters.errors import FIELDS, ScanFormatError

PathLike = str | os.PathLike[str]

LABEL_CANDIDATES = ("label", "instance", "leaf", "class")
METRE_DIAGONAL = 10.0  # a finite bounding-box diagonal below this many file units means metres
_SCALE = {"mm": 1.0, "m": 1000.0}
_HEAD_BYTES = 1 << 18
_NA = ["nan", "NaN", "NAN", "-nan", "-NaN", "+nan", "NA", "NULL", "null"]
_NAME = re.compile(r"^/*[A-Za-z_][\w.\-:]*$")  # a column name in a header line
_ALIASES = {"red": "r", "green": "g", "blue": "b"}
_RGB_TRIOS = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_MAGIC = (
    (b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"PK\x03\x04", "a ZIP archive"),
    (b"\x1f\x8b", "a gzip archive"), (b"LASF", "a LAS/LAZ file (not supported; convert it to PLY)"),
    (b"%PDF", "a PDF document"), (b"ASTM-E57", "an E57 file (not supported; convert it to PLY)"),
)  # fmt: skip


# ----------------------------------------------------------------------------------------- errors


class PointsArgumentError(ScanFormatError):
    """A ``ScanFormatError`` whose ``field`` names a reader argument ("columns", "label_property",
    "label_from", "units") rather than an uploaded file. ``errors.FIELDS`` does not list those names
    (yet), so this subclass skips the check; once they are added a plain ScanFormatError is raised."""

    def __init__(self, message: str, *, field: str) -> None:
        if field in FIELDS:
            super().__init__(message, field=field)
            return
        if not message.startswith(f"{field}:"):
            message = f"{field}: {message}"
        ValueError.__init__(self, message)
        self.field = field
        self.message = message


def _fail(msg: str, field: str = "cloud") -> ScanFormatError:
    if field in FIELDS:
        return ScanFormatError(f"{field}: {msg}", field=field)
    return PointsArgumentError(msg, field=field)


# ------------------------------------------------------------------------------------ value types


@dataclass(frozen=True)
class PointTable:
    """Points of one file. xyz (N, 3) float64 mm (non-finite rows dropped); rgb (N, 3) uint8 or None;
    labels (N,) int64 leaf instance labels (<= 0: not a leaf) or None; ``units`` are the file's units
    (given or detected); ``n_rows`` counts the rows before non-finite points were dropped."""

    xyz: np.ndarray
    rgb: np.ndarray | None
    labels: np.ndarray | None
    units: str
    units_detected: bool
    fmt: str
    label_source: str | None
    n_rows: int


@dataclass(frozen=True)
class PointInfo:
    """Result of ``validate_points``. ``n_points``: rows in the file (declared count for binary bodies,
    non-finite points included); ``n_labels``: distinct labels > 0 when the body was parsed (text and
    ASCII files), None for binary ones or without labels; ``label_name``: the label property / column,
    or the ``label_from`` spec; ``organized_size``: (width, height) of an organized cloud or None."""

    n_points: int
    fmt: str
    has_color: bool
    has_labels: bool
    n_labels: int | None
    label_name: str | None
    organized_size: tuple[int, int] | None


@dataclass(frozen=True)
class LabelRule:
    """``label_from`` parsed: points whose ``class_column`` is one of ``class_values`` are leaves."""

    class_column: str
    class_values: tuple[int, ...]
    instance_column: str | None
    spec: str

    def describe(self, kind: str = "column") -> str:
        vals = (
            f"== {self.class_values[0]}" if len(self.class_values) == 1
            else f"in ({', '.join(map(str, self.class_values))})"
        )  # fmt: skip
        if self.instance_column is None:
            return f"{kind} {self.class_column} {vals}, one label per class value"
        return f"{kind} {self.instance_column} where {self.class_column} {vals}"


@dataclass
class _Raw:
    """A file's points before labels, filtering and scaling."""

    xyz: np.ndarray  # (N, 3) float, file units; may be a (read-only) view
    xyz_owned: bool  # True: a float64 array this module made and may scale in place
    rgb: np.ndarray | None
    columns: dict[str, np.ndarray]  # 1-D per-point arrays by name
    kind: str  # "property" | "field" | "column": how label_source names them
    fmt: str


# --------------------------------------------------------------------------------- small parsers


def _check_units(units: str | None) -> str | None:
    if units is None:
        return None
    u = units.strip().lower() if isinstance(units, str) else units
    if u not in _SCALE:
        raise _fail(f"units must be 'mm' or 'm' (or None to detect them), not {units!r}", "units")
    return u


def _norm_name(name: str) -> str:
    n = name.strip().strip("\"'").lstrip("/").strip().lower()
    return _ALIASES.get(n, n)


def parse_columns(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Column names for a text file: "x,y,z,r,g,b,label" (commas and/or spaces) or a sequence of names.

    Names are lower-cased; red/green/blue become r/g/b; ``_`` or ``-`` marks a skipped column (returned
    as ``_``). x, y and z are required, names may not repeat. Raises ScanFormatError(field="columns").
    """
    if isinstance(spec, str):
        parts = [p for p in re.split(r"[,\s]+", spec.strip()) if p != ""] if spec.strip() else []
        if "," in spec and any(p.strip() == "" for p in spec.strip().strip(",").split(",")):
            raise _fail(f"empty column name in {spec!r} (use _ to skip a column)", "columns")
    else:
        parts = [str(p) for p in spec]
    names: list[str] = []
    for p in parts:
        n = _norm_name(p)
        if n in ("_", "-"):
            names.append("_")
            continue
        if not n:
            raise _fail(f"empty column name in {spec!r} (use _ to skip a column)", "columns")
        if not re.fullmatch(r"[a-z0-9_][a-z0-9_.:\-]*", n):
            raise _fail(f"bad column name {p!r} in {spec!r}", "columns")
        if n in names:
            raise _fail(f"column {n!r} is named twice in {spec!r}", "columns")
        names.append(n)
    missing = [k for k in ("x", "y", "z") if k not in names]
    if missing:
        raise _fail(f"the spec {spec!r} lacks {', '.join(missing)} (x, y and z are required)", "columns")
    return tuple(names)


_RULE = re.compile(r"^\s*([^\s=:,]+)\s*=\s*([-+]?\d+(?:\s*,\s*[-+]?\d+)*)\s*(?::\s*([^\s=:,]+)\s*)?$")


def parse_label_from(spec: str) -> LabelRule:
    """Parse ``"class=3:instance"``, ``"class=3,4:instance"`` or ``"class=3"`` into a ``LabelRule``.

    Raises ScanFormatError(field="label_from") for anything else.
    """
    m = _RULE.match(spec) if isinstance(spec, str) else None
    if m is None:
        raise _fail(
            f"cannot parse {spec!r}; expected CLASS_COLUMN=V[,V...][:INSTANCE_COLUMN], "
            "e.g. 'class=3:instance'",
            "label_from",
        )
    values = tuple(dict.fromkeys(int(v) for v in m.group(2).split(",")))
    return LabelRule(m.group(1), values, m.group(3), spec.strip())


def _resolve(names: Sequence[str], want: str) -> str | None:
    """The name in ``names`` meaning ``want``: exact, case-insensitive, or with a ``scalar_`` prefix."""
    if want in names:
        return want
    low = want.lower()
    for cand in (low, "scalar_" + low):
        for n in names:
            if n.lower() == cand:
                return n
    return None


# ------------------------------------------------------------------------------------ labels


@dataclass(frozen=True)
class _LabelPlan:
    source: str  # PointTable.label_source
    name: str  # PointInfo.label_name
    column: str | None = None  # plain label column
    rule: LabelRule | None = None
    class_column: str | None = None
    instance_column: str | None = None


def _plan_labels(
    names: Sequence[str], kind: str, fname: str, label_property: str | None, label_from: str | None
) -> _LabelPlan | None:
    avail = ", ".join(names)
    if label_property is not None and label_from is not None:
        raise _fail("give label_property or label_from, not both", "label_from")
    if label_from is not None:
        rule = parse_label_from(label_from)
        wanted = [rule.class_column] + ([rule.instance_column] if rule.instance_column else [])
        found = [_resolve(names, w) for w in wanted]
        unknown = [w for w, f in zip(wanted, found, strict=True) if f is None]
        if unknown:
            raise _fail(
                f"{fname} has no {kind} {', '.join(repr(u) for u in unknown)} (it has: {avail})", "label_from"
            )
        cls_col = found[0]
        inst_col = found[1] if rule.instance_column else None
        shown = LabelRule(str(cls_col), rule.class_values, inst_col, rule.spec)
        return _LabelPlan(shown.describe(kind), rule.spec, rule=rule, class_column=cls_col,
                          instance_column=inst_col)  # fmt: skip
    if label_property is not None:
        col = _resolve(names, label_property.strip())
        if col is None:
            raise _fail(f"{fname} has no {kind} {label_property!r} (it has: {avail})", "label_property")
        return _LabelPlan(f"{kind} '{col}'", col, column=col)
    for cand in LABEL_CANDIDATES:
        col = _resolve(names, cand)
        if col is not None:
            return _LabelPlan(f"{kind} '{col}'", col, column=col)
    return None


def _int_values(a: np.ndarray, what: str, fname: str, field: str) -> np.ndarray:
    """(N,) int64 from an integer or float column; NaN -> 0; non-integer floats are an error."""
    if a.dtype.kind in "iub":
        return a.astype(np.int64)
    a = np.asarray(a, dtype=np.float64)
    fin = np.isfinite(a)
    if fin.all():
        bad = a != np.round(a)
        if bad.any():
            raise _fail(f"{what} of {fname} holds non-integer values (e.g. {float(a[bad][0]):g})", field)
        return a.astype(np.int64)
    out = np.zeros(a.shape, dtype=np.int64)
    v = a[fin]
    bad = v != np.round(v)
    if bad.any():
        raise _fail(f"{what} of {fname} holds non-integer values (e.g. {float(v[bad][0]):g})", field)
    out[fin] = v.astype(np.int64)
    return out


def _apply_plan(plan: _LabelPlan, cols: Mapping[str, np.ndarray], kind: str, fname: str) -> np.ndarray:
    if plan.column is not None:
        return _int_values(cols[plan.column], f"{kind} '{plan.column}'", fname, "label_property")
    rule = plan.rule
    assert rule is not None and plan.class_column is not None
    cls = np.asarray(cols[plan.class_column])
    n = cls.shape[0]
    labels = np.zeros(n, dtype=np.int64)
    if n and not np.isin(cls, rule.class_values).any():
        present = np.unique(cls[np.isfinite(cls)] if cls.dtype.kind == "f" else cls)
        shown = ", ".join(f"{v:g}" for v in present[:20]) + (" ..." if present.size > 20 else "")
        raise _fail(f"{rule.spec!r} selects no point of {fname}: {kind} {plan.class_column} holds "
                    f"{shown or 'no finite values'}", "label_from")  # fmt: skip
    if plan.instance_column is None:
        for i, v in enumerate(rule.class_values):
            labels[cls == v] = i + 1
        return labels
    inst = _int_values(cols[plan.instance_column], f"{kind} '{plan.instance_column}'", fname, "label_from")
    base = 0
    for v in rule.class_values:
        sel = cls == v
        if not sel.any():
            continue
        vals = inst[sel]
        lo = int(vals.min())
        vals = vals + (1 - lo) if lo <= 0 else vals
        labels[sel] = vals + base
        base = int(labels[sel].max())
    return labels


# --------------------------------------------------------------------------------------- sniff


def _head(path: PathLike, name: str, nbytes: int = _HEAD_BYTES) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(nbytes)
    except OSError as exc:
        raise _fail(f"cannot read {name}: {exc.strerror or exc}") from exc


def _is_pcd_head(head: bytes) -> bool:
    for raw in head[:4096].split(b"\n")[:40]:
        line = raw.strip()
        if not line:
            continue
        if line.startswith(b"#"):
            if b".PCD" in line.upper():
                return True
            continue
        word = line.split()[0].upper()
        return word in (b"VERSION", b"FIELDS", b"COLUMNS")
    return False


def sniff_points(path: PathLike) -> str:
    """ "ply", "pcd" or "text" from the first bytes of the file; ScanFormatError(field="cloud") for
    anything else (empty, binary junk, images, archives)."""
    name = Path(path).name
    head = _head(path, name)
    return _sniff(head, name, os.path.getsize(path))


def _sniff(head: bytes, name: str, size: int) -> str:
    if not head.strip():
        raise _fail(f"{name} is empty" if size == 0 else f"{name} holds only whitespace, no points")
    if re.match(rb"ply[ \t]*\r?\n", head):
        return "ply"
    for magic, what in _MAGIC:
        if head.startswith(magic):
            raise _fail(f"{name} is {what}, not a point cloud (PLY, PCD or a text table)")
    if _is_pcd_head(head):
        return "pcd"
    if _text_layout(head, name, complete=size <= len(head)) is not None:
        return "text"
    raise _fail(f"{name} is not a point file (no PLY or PCD header and no rows of numbers)")


# ---------------------------------------------------------------------------------------- text


@dataclass(frozen=True)
class _TextLayout:
    sep: str  # "," | ";" | r"\s+"
    decimal: str  # "." | ","
    header: tuple[str, ...] | None
    skiprows: int  # raw lines before the first data row
    n_cols: int  # values on the first data row (0: no data row)
    first_row: int  # 1-based line number of the first data row (0: none)


def _tokens(s: str, sep: str) -> list[str]:
    if sep == r"\s+":
        return s.split()
    toks = [t.strip() for t in s.split(sep)]
    if toks and toks[-1] == "":
        toks.pop()  # one trailing separator
    return toks


def _num(tok: str, decimal: str) -> bool:
    try:
        float(tok.replace(",", ".") if decimal == "," else tok)
    except ValueError:
        return False
    return True


def _text_layout(head: bytes, name: str, *, complete: bool) -> _TextLayout | None:
    """How a text point file is laid out, from its first bytes; None if it is not such a file."""
    if b"\x00" in head:
        return None
    if not complete:
        cut = head.rfind(b"\n")
        head = head[: cut + 1] if cut >= 0 else head
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    text = text.removeprefix("\ufeff")
    lines = text.split("\n")
    meaningful: list[tuple[int, str]] = []
    for i, line in enumerate(lines):
        s = line.split("#", 1)[0].strip()
        if s:
            meaningful.append((i, s))
        if len(meaningful) >= 3:
            break
    if not meaningful:
        return None
    header: tuple[str, ...] | None = None
    k = 0

    def sep_of(s: str) -> str:
        return ";" if ";" in s else "," if "," in s else r"\s+"

    first = meaningful[0][1]
    sep0 = sep_of(first)
    toks0 = _tokens(first, sep0)
    dec0 = "," if sep0 == ";" and any("," in t for t in toks0) else "."
    if not all(_num(t, dec0) for t in toks0):
        if not all(_NAME.match(t.strip("\"'")) for t in toks0):
            return None  # neither numbers nor column names
        k = 1
    elif (
        len(toks0) == 1 and len(meaningful) > 1 and re.fullmatch(r"\d+", toks0[0])
        and len(_tokens(meaningful[1][1], sep_of(meaningful[1][1]))) >= 3
    ):  # fmt: skip
        k = 1  # Leica PTS point count line
    if k >= len(meaningful):
        if k == 1 and len(toks0) >= 2 and not all(_num(t, dec0) for t in toks0):
            return _TextLayout(sep0, ".", tuple(toks0), meaningful[0][0] + 1, 0, 0)
        return None
    row_i, row = meaningful[k]
    sep = sep_of(row)
    toks = _tokens(row, sep)
    decimal = "," if sep == ";" and any("," in t for t in toks) else "."
    if not all(_num(t, decimal) for t in toks):
        return None
    if k == 1 and not all(_num(t, dec0) for t in toks0):
        htoks = _tokens(first, sep) if (sep != r"\s+" and sep in first) else first.split()
        header = tuple(htoks)
    return _TextLayout(sep, decimal, header, row_i, len(toks), row_i + 1)


def _diagnose_text(path: PathLike, lay: _TextLayout, name: str, exc: Exception) -> ScanFormatError:
    """Find the first bad row of a text file pandas refused (error path only; a Python loop)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for lineno, line in enumerate(fh, start=1):
                if lineno <= lay.skiprows:
                    continue
                s = line.split("#", 1)[0].strip()
                if not s:
                    continue
                toks = _tokens(s, lay.sep)
                if len(toks) != lay.n_cols:
                    return _fail(
                        f"{name} line {lineno} has {len(toks)} values but line {lay.first_row} has "
                        f"{lay.n_cols} (every row needs the same number of columns)"
                    )
                for j, t in enumerate(toks, start=1):
                    if t == "":
                        return _fail(f"{name} line {lineno}, column {j} is empty")
                    if not _num(t, lay.decimal):
                        return _fail(f"{name} line {lineno}, column {j}: non-numeric value {t[:40]!r}")
    except OSError:
        pass
    return _fail(f"cannot parse {name} as a point table: {str(exc)[:200]}")


def _rgb_from_columns(cols: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 3) uint8 from three numeric columns: 0..1 floats are scaled by 255, others clipped."""
    arrs = [np.asarray(c) for c in cols]
    if all(a.dtype == np.uint8 for a in arrs):
        return np.stack(arrs, axis=1)
    f = np.stack([np.asarray(a, dtype=np.float64) for a in arrs], axis=1)
    f = np.nan_to_num(f, nan=0.0, posinf=255.0, neginf=0.0)
    if f.size and f.max() <= 1.0 and f.min() >= 0.0 and np.any(f != np.round(f)):
        f = f * 255.0
    return np.clip(np.round(f), 0, 255).astype(np.uint8)


def _byte_cols(table: np.ndarray, j: int) -> bool:
    v = table[:, j : j + 3]
    return bool(v.size) and bool(np.all((v >= 0) & (v <= 255) & (v == np.round(v))))


def _read_text(path: PathLike, name: str, columns: str | Sequence[str] | None) -> _Raw:
    import pandas as pd

    spec = parse_columns(columns) if columns is not None else None
    head = _head(path, name)
    lay = _text_layout(head, name, complete=os.path.getsize(path) <= len(head))
    if lay is None:
        raise _fail(f"{name} is not a point file (no PLY or PCD header and no rows of numbers)")
    if lay.n_cols == 0:
        table = np.empty((0, len(lay.header or ()) or 3))
    else:
        kw: dict = {}
        if lay.sep != r"\s+":
            kw["skipinitialspace"] = True
            kw["usecols"] = range(lay.n_cols)  # tolerates one trailing separator
        try:
            df = pd.read_csv(
                path, sep=lay.sep, header=None, skiprows=lay.skiprows, comment="#", engine="c",
                dtype=np.float64, keep_default_na=False, na_values=_NA, decimal=lay.decimal,
                skip_blank_lines=True, encoding="utf-8-sig", **kw,
            )  # fmt: skip
        except (ValueError, pd.errors.ParserError, UnicodeDecodeError) as exc:
            raise _diagnose_text(path, lay, name, exc) from exc
        table = df.to_numpy(dtype=np.float64, copy=False)
    n_cols = table.shape[1]
    if lay.n_cols and n_cols != lay.n_cols:
        raise _diagnose_text(path, lay, name, ValueError(f"{n_cols} columns parsed, {lay.n_cols} expected"))
    if spec is not None:
        if len(spec) > n_cols:
            raise _fail(f"the spec names {len(spec)} columns but {name} has {n_cols}", "columns")
        names = list(spec)
    elif lay.header is not None:
        names = [_norm_name(h) for h in lay.header]
        if len(names) > n_cols and lay.n_cols:
            raise _fail(f"{name}'s header names {len(names)} columns but its rows have {n_cols} values")
        missing = [k for k in ("x", "y", "z") if k not in names]
        if missing:
            raise _fail(
                f"{name}'s header ({', '.join(lay.header)}) has no {', '.join(missing)} column; "
                "name the columns with columns='x,y,z,...'"
            )
        seen: dict[str, int] = {}
        for i, n in enumerate(names):
            if n in seen or not n:
                names[i] = f"col{i + 1}"
            seen[names[i]] = i
    else:
        if n_cols < 3:
            raise _fail(f"{name} has {n_cols} column{'s' if n_cols != 1 else ''}; x y z need 3")
        names = ["x", "y", "z"]
        rgb_at = None
        if Path(name).suffix.lower() == ".pts" and n_cols >= 7 and _byte_cols(table, 4):
            rgb_at = 4
        elif n_cols >= 6 and _byte_cols(table, 3):
            rgb_at = 3
        for j in range(3, n_cols):
            names.append(f"col{j + 1}")
        if rgb_at is not None:
            names[rgb_at : rgb_at + 3] = ["r", "g", "b"]
            if rgb_at == 4:
                names[3] = "intensity"
    cols = {n: table[:, j] for j, n in enumerate(names) if n != "_" and j < n_cols}
    xyz = np.empty((table.shape[0], 3), dtype=np.float64)
    for j, k in enumerate(("x", "y", "z")):
        xyz[:, j] = cols[k]
    rgb = _rgb_from_columns([cols["r"], cols["g"], cols["b"]]) if {"r", "g", "b"} <= cols.keys() else None
    return _Raw(xyz, True, rgb, cols, "column", "text")


# ----------------------------------------------------------------------------------------- PCD


@dataclass(frozen=True)
class _PcdField:
    name: str  # unique ("_" padding fields become "_pad<i>")
    dtype: str  # numpy code, e.g. "<f4"
    count: int
    pad: bool


@dataclass(frozen=True)
class _PcdHeader:
    fields: tuple[_PcdField, ...]
    width: int
    height: int
    points: int
    data: str  # "ascii" | "binary" | "binary_compressed"
    offset: int  # bytes before the body

    def row_bytes(self, *, compressed: bool = False) -> int:
        return sum(np.dtype(f.dtype).itemsize * f.count for f in self.fields if not (compressed and f.pad))

    def names(self) -> list[str]:
        return [f.name for f in self.fields if f.count == 1 and not f.pad]


_PCD_KEYS = (
    "VERSION",
    "FIELDS",
    "COLUMNS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "VIEWPOINT",
    "POINTS",
)


def _pcd_header(path: PathLike, name: str) -> _PcdHeader:
    head = _head(path, name, 1 << 20)
    m = re.search(rb"(?m)^[ \t]*DATA\b[^\n]*(\n|$)", head)
    if m is None:
        raise _fail(f"{name}: PCD header has no DATA line (truncated or not a PCD file)")
    keys: dict[str, list[str]] = {}
    for lineno, raw in enumerate(head[: m.start()].split(b"\n"), start=1):
        line = raw.decode("latin-1").strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        key = parts[0].upper()
        if key not in _PCD_KEYS:
            raise _fail(f"{name}: PCD header line {lineno}: unknown keyword {parts[0][:40]!r}")
        if key == "COLUMNS":
            key = "FIELDS"
        if key in keys:
            raise _fail(f"{name}: PCD header line {lineno}: {key} given twice")
        keys[key] = parts[1:]
    data_words = m.group(0).decode("latin-1").split()
    data = data_words[1].lower() if len(data_words) > 1 else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise _fail(f"{name}: unsupported PCD DATA kind {data or '(none)'!r} "
                    "(expected ascii, binary or binary_compressed)")  # fmt: skip
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS"):
        if key not in keys:
            raise _fail(f"{name}: PCD header has no {key} line")

    def ints(key: str) -> list[int]:
        try:
            vals = [int(v) for v in keys[key]]
        except ValueError as exc:
            raise _fail(f"{name}: PCD header {key} must hold integers, not {' '.join(keys[key])!r}") from exc
        if any(v < 0 for v in vals):
            raise _fail(f"{name}: PCD header {key} holds a negative value")
        return vals

    fnames = keys["FIELDS"]
    sizes = ints("SIZE")
    types = [t.upper() for t in keys["TYPE"]]
    counts = ints("COUNT") if "COUNT" in keys else [1] * len(fnames)
    if not fnames:
        raise _fail(f"{name}: PCD header FIELDS is empty")
    for key, vals in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(vals) != len(fnames):
            raise _fail(f"{name}: PCD header FIELDS has {len(fnames)} entries but {key} has {len(vals)}")
    points = ints("POINTS")
    if len(points) != 1:
        raise _fail(f"{name}: PCD header POINTS must be one integer")
    n = points[0]
    width = ints("WIDTH")[0] if keys.get("WIDTH") else n
    height = ints("HEIGHT")[0] if keys.get("HEIGHT") else 1
    if width * height != n:
        raise _fail(f"{name}: PCD header WIDTH x HEIGHT = {width} x {height} but POINTS is {n}")
    fields: list[_PcdField] = []
    used: set[str] = set()
    for i, (fn, sz, ty, ct) in enumerate(zip(fnames, sizes, types, counts, strict=True)):
        kind = {"F": "f", "I": "i", "U": "u"}.get(ty)
        ok = kind is not None and (sz in (1, 2, 4, 8) if kind != "f" else sz in (2, 4, 8))
        if not ok:
            raise _fail(f"{name}: PCD field {fn!r} has TYPE {ty} with SIZE {sz} (not supported)")
        if ct < 1:
            raise _fail(f"{name}: PCD field {fn!r} has COUNT {ct}")
        pad = fn == "_"
        uname = f"_pad{i}" if pad else fn
        if uname in used:
            uname = f"{fn}_{i}"
        used.add(uname)
        fields.append(_PcdField(uname, f"<{kind}{sz}", ct, pad))
    names = {f.name for f in fields if f.count == 1}
    missing = [k for k in ("x", "y", "z") if k not in names]
    if missing:
        raise _fail(f"{name}: PCD FIELDS lack {', '.join(missing)} (fields: {' '.join(fnames)})")
    return _PcdHeader(tuple(fields), width, height, n, data, m.end())


def _pcd_check_body(path: PathLike, h: _PcdHeader, name: str) -> tuple[int, int] | None:
    """Raise when a binary body is shorter than declared; (compressed, raw) sizes for compressed."""
    have = os.path.getsize(path) - h.offset
    if h.data == "binary":
        need = h.points * h.row_bytes()
        if have < need:
            raise _fail(f"{name}: PCD header declares {h.points} points ({need} bytes) but the body has "
                        f"{have} bytes (truncated)")  # fmt: skip
        return None
    if h.data == "binary_compressed":
        need_raw = h.points * h.row_bytes(compressed=True)
        if have < 8:
            if h.points == 0:
                return (0, 0)
            raise _fail(f"{name}: PCD header declares {h.points} points but the compressed body is missing")
        with open(path, "rb") as fh:
            fh.seek(h.offset)
            csize, usize = (int(v) for v in np.frombuffer(fh.read(8), dtype="<u4"))
        if usize != need_raw:
            raise _fail(f"{name}: PCD compressed body says {usize} raw bytes but {h.points} points of the "
                        f"declared fields need {need_raw}")  # fmt: skip
        if have - 8 < csize:
            raise _fail(f"{name}: PCD compressed body declares {csize} bytes but the file has {have - 8} "
                        f"after the sizes (truncated; {h.points} points declared)")  # fmt: skip
        return csize, usize
    return None


def _adjacent_view(rec: np.ndarray, keys: tuple[str, ...]) -> np.ndarray | None:
    """(N, k) strided view of k adjacent same-typed fields of a record array, else None."""
    dt = rec.dtype
    if dt.fields is None or rec.ndim != 1 or rec.shape[0] == 0 or any(k not in dt.fields for k in keys):
        return None
    f = [dt.fields[k] for k in keys]
    t = f[0][0]
    if t.shape != () or any(x[0] != t or x[1] != f[0][1] + i * t.itemsize for i, x in enumerate(f)):
        return None
    if not rec.flags.c_contiguous:
        return None
    return np.ndarray((rec.shape[0], len(keys)), dtype=t, buffer=rec, offset=f[0][1],
                      strides=(dt.itemsize, t.itemsize))  # fmt: skip


def _unpack_rgb(col: np.ndarray, dtype: str) -> np.ndarray:
    """(N, 3) uint8 from a packed 0x00RRGGBB field stored as float32 bit pattern or (u)int32."""
    if dtype[1] == "f":
        packed = np.ascontiguousarray(col, dtype=np.float32).view(np.uint32)
    else:
        packed = np.asarray(col).astype(np.uint32, copy=False)
    out = np.empty((packed.shape[0], 3), dtype=np.uint8)
    out[:, 0] = packed >> 16
    out[:, 1] = packed >> 8
    out[:, 2] = packed
    return out


def _read_pcd(path: PathLike, name: str) -> _Raw:
    h = _pcd_header(path, name)
    sizes = _pcd_check_body(path, h, name)
    n = h.points
    cols: dict[str, np.ndarray] = {}
    xyz: np.ndarray | None = None
    owned = False
    if h.data == "binary":
        dt = np.dtype(
            [(f.name, f.dtype) if f.count == 1 else (f.name, f.dtype, (f.count,)) for f in h.fields]
        )
        rec = np.fromfile(path, dtype=dt, count=n, offset=h.offset)
        if rec.shape[0] != n:
            raise _fail(f"{name}: PCD header declares {n} points but the body has {rec.shape[0]}")
        for f in h.fields:
            if f.count == 1 and not f.pad:
                cols[f.name] = rec[f.name]
        xyz = _adjacent_view(rec, ("x", "y", "z"))
    elif h.data == "binary_compressed":
        assert sizes is not None
        csize, usize = sizes
        with open(path, "rb") as fh:
            fh.seek(h.offset + 8)
            comp = fh.read(csize)
        try:
            raw = np.frombuffer(lzf_decompress(comp, usize), dtype=np.uint8)
        except ValueError as exc:
            raise _fail(f"{name}: PCD compressed body is corrupt ({exc})") from exc
        off = 0
        for f in h.fields:
            if f.pad:
                continue
            nb = np.dtype(f.dtype).itemsize * f.count * n
            if f.count == 1:
                cols[f.name] = raw[off : off + nb].view(f.dtype)
            off += nb
        xyz = np.empty((n, 3), dtype=np.float64)
        for j, k in enumerate(("x", "y", "z")):
            xyz[:, j] = cols[k]
        owned = True
    else:
        cols = _read_pcd_ascii(path, h, name)
    if xyz is None:
        xyz = np.empty((n, 3), dtype=np.float64)
        for j, k in enumerate(("x", "y", "z")):
            xyz[:, j] = cols[k]
        owned = True
    rgb = None
    types = {f.name: f.dtype for f in h.fields}
    for packed in ("rgb", "rgba"):
        if packed in cols and np.dtype(types[packed]).itemsize == 4:
            rgb = _unpack_rgb(cols[packed], types[packed])
            break
    if rgb is None:
        for trio in _RGB_TRIOS:
            if all(k in cols for k in trio):
                rgb = _rgb_from_columns([cols[k] for k in trio])
                break
    return _Raw(xyz, owned, rgb, cols, "field", f"pcd-{h.data}")


def _read_pcd_ascii(path: PathLike, h: _PcdHeader, name: str) -> dict[str, np.ndarray]:
    import pandas as pd

    flat: list[tuple[_PcdField, int]] = [(f, i) for f in h.fields for i in range(f.count)]
    if h.points == 0:
        return {f.name: np.empty(0, dtype=f.dtype) for f in h.fields if f.count == 1 and not f.pad}
    with open(path, "rb") as fh:
        fh.seek(h.offset)
        try:
            df = pd.read_csv(
                fh, sep=r"\s+", header=None, nrows=h.points, engine="c", dtype=np.float64,
                keep_default_na=False, na_values=_NA, skip_blank_lines=True,
            )  # fmt: skip
        except (ValueError, pd.errors.ParserError, UnicodeDecodeError) as exc:
            raise _fail(f"{name}: PCD ascii body cannot be parsed: {str(exc)[:200]}") from exc
    table = df.to_numpy(dtype=np.float64, copy=False)
    if table.shape[1] != len(flat):
        raise _fail(
            f"{name}: PCD ascii rows have {table.shape[1]} values but FIELDS/COUNT declare {len(flat)}"
        )
    if table.shape[0] < h.points:
        raise _fail(
            f"{name}: PCD header declares {h.points} points but the ascii body has {table.shape[0]} rows"
        )
    cols: dict[str, np.ndarray] = {}
    j = 0
    for f in h.fields:
        if f.count == 1 and not f.pad:
            v = table[:, j]
            if f.name in ("rgb", "rgba") and f.dtype == "<f4":
                cols[f.name] = v.astype(np.float32)  # the float's bit pattern holds the colour
            elif f.dtype[1] in "iu":
                cols[f.name] = v if not np.isfinite(v).all() else v.astype(f.dtype)
            else:
                cols[f.name] = v
        j += f.count
    return cols


# ----------------------------------------------------------------------------------------- LZF


def lzf_decompress(data: bytes | bytearray | memoryview, out_len: int) -> bytearray:
    """Decompress an LZF stream (liblzf's format, which PCL's ``binary_compressed`` uses) into
    ``out_len`` bytes; raises ValueError when the stream is corrupt or decodes to another length.

    A plain Python loop over the tokens (a literal run of 1-32 bytes, or a back-reference of 3-264
    bytes at most 8 KiB back) with memoryview slice copies: ~0.35 us per token on an idle core; float
    columns compress into ~5 tokens per point, so ~1-2 s per million points. (A numpy version that
    finds the tokens by speculative per-block walks and resolves back-references by pointer jumping
    was 1.5-3x slower here: the label and colour columns make reference chains thousands deep.)
    """
    src = memoryview(data).cast("B") if not isinstance(data, bytes) else data
    out = bytearray(out_len)
    mv = memoryview(out)
    ip = op = 0
    n = len(src)
    try:
        while ip < n:
            c = src[ip]
            if c < 32:  # literal run of c + 1 bytes
                e = ip + c + 2
                oe = op + c + 1
                mv[op:oe] = src[ip + 1 : e]
                ip = e
                op = oe
            else:  # back-reference: length (c >> 5) + 2 (+ next byte if 7), offset 13 bits + 1
                ln = (c >> 5) + 2
                if ln == 9:
                    ln += src[ip + 1]
                    ref = op - ((c & 31) << 8) - src[ip + 2] - 1
                    ip += 3
                else:
                    ref = op - ((c & 31) << 8) - src[ip + 1] - 1
                    ip += 2
                oe = op + ln
                if ref < 0:
                    raise ValueError(f"a back-reference at byte {ip} points before the start of the data")
                if ref + ln <= op:
                    mv[op:oe] = mv[ref : ref + ln]
                else:  # the run overlaps itself: repeat the op - ref bytes before it
                    if oe > out_len:
                        raise ValueError(f"the stream decodes to more than {out_len} bytes")
                    d = op - ref
                    mv[op:oe] = (out[ref:op] * (ln // d + 1))[:ln]
                op = oe
    except (IndexError, TypeError) as exc:
        raise ValueError(f"the stream ends inside a token ({exc})") from exc
    except ValueError as exc:
        if "back-reference" in str(exc) or "more than" in str(exc):
            raise
        raise ValueError(f"the stream decodes to more than {out_len} bytes or ends inside a token") from exc
    if op != out_len:
        raise ValueError(f"the stream decodes to {op} bytes, not {out_len}")
    return out


# ----------------------------------------------------------------------------------------- PLY


def _ply_error(exc: ScanFormatError, path: PathLike, name: str) -> ScanFormatError:
    msg = exc.message.removeprefix("cloud:").strip().replace(str(path), name)
    return _fail(f"{name}: {msg}")


def _ply_columns(verts: _ply.PlyVertices) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {"x": verts.xyz[:, 0], "y": verts.xyz[:, 1], "z": verts.xyz[:, 2]}
    cols.update(verts.props)
    return cols


def _read_ply(path: PathLike, name: str) -> tuple[_Raw, _ply.PlyHeader]:
    try:
        header = _ply.read_header(path)
        verts = _ply.read_vertices(path, header=header)
    except ScanFormatError as exc:
        raise _ply_error(exc, path, name) from exc
    raw = _Raw(verts.xyz, False, verts.rgb, _ply_columns(verts), "property", f"ply-{header.fmt}")
    return raw, header


def _ply_names(header: _ply.PlyHeader) -> list[str]:
    v = header.element("vertex")
    return [p.name for p in v.properties] if v is not None else []


# -------------------------------------------------------------------------------------- public


def _finish(raw: _Raw, name: str, units: str | None, plan: _LabelPlan | None) -> PointTable:
    n = raw.xyz.shape[0]
    if n == 0:
        raise _fail(f"{name} holds 0 points")
    labels = _apply_plan(plan, raw.columns, raw.kind, name) if plan is not None else None
    xyz = raw.xyz
    finite = np.isfinite(xyz).all(axis=1)
    rgb = raw.rgb
    if finite.all():
        out = xyz if (raw.xyz_owned and xyz.dtype == np.float64) else xyz.astype(np.float64)
    else:
        k = int(finite.sum())
        if k == 0:
            raise _fail(f"{name} has {n} points but none with finite coordinates (all NaN/inf)")
        out = np.empty((k, 3), dtype=np.float64)
        for j in range(3):  # column by column: one full copy plus a temporary column
            out[:, j] = xyz[:, j][finite]
        rgb = rgb[finite] if rgb is not None else None
        labels = labels[finite] if labels is not None else None
    detected = units is None
    if units is None:
        diag = float(np.linalg.norm(out.max(axis=0) - out.min(axis=0)))
        units = "m" if diag < METRE_DIAGONAL else "mm"
    if _SCALE[units] != 1.0:
        out *= _SCALE[units]
    return PointTable(
        xyz=out, rgb=rgb, labels=labels, units=units, units_detected=detected, fmt=raw.fmt,
        label_source=plan.source if plan is not None else None, n_rows=n,
    )  # fmt: skip


def _no_columns_for(kind: str, name: str, columns: object) -> None:
    if columns is not None:
        raise _fail(f"columns names the columns of text files; {name} is a {kind} file whose header "
                    "names its own", "columns")  # fmt: skip


def read_points(
    path: PathLike,
    *,
    units: str | None = None,
    columns: str | Sequence[str] | None = None,
    label_property: str | None = None,
    label_from: str | None = None,
) -> PointTable:
    """Read a PLY, PCD or text point file into a ``PointTable`` (xyz in mm). See the module docstring
    for the formats, the label and unit rules; raises ScanFormatError for every malformed input."""
    name = Path(path).name
    units = _check_units(units)
    kind = sniff_points(path)
    if kind == "ply":
        _no_columns_for("PLY", name, columns)
        raw, header = _read_ply(path, name)
        plan = _plan_labels(_ply_names(header), raw.kind, name, label_property, label_from)
    elif kind == "pcd":
        _no_columns_for("PCD", name, columns)
        raw = _read_pcd(path, name)
        plan = _plan_labels(list(raw.columns), raw.kind, name, label_property, label_from)
    else:
        raw = _read_text(path, name, columns)
        plan = _plan_labels(list(raw.columns), raw.kind, name, label_property, label_from)
    return _finish(raw, name, units, plan)


def _check_max(n: int, max_points: int | None, name: str) -> None:
    if max_points is not None and n > max_points:
        raise _fail(f"{name} has {n} points, more than the limit of {max_points}")


def _n_labels(labels: np.ndarray | None) -> int | None:
    if labels is None:
        return None
    return int(np.unique(labels[labels > 0]).size)


def validate_points(
    path: PathLike,
    *,
    units: str | None = None,
    columns: str | Sequence[str] | None = None,
    label_property: str | None = None,
    label_from: str | None = None,
    max_points: int | None = None,
) -> PointInfo:
    """Cheap check of an uploaded point file: the header and body size of binary PLY / PCD (their
    bodies are not parsed), a full parse of text and ASCII files. Raises what ``read_points`` would
    for the same arguments (for binary bodies: as far as the header and size tell)."""
    name = Path(path).name
    units = _check_units(units)
    kind = sniff_points(path)
    if kind == "ply":
        _no_columns_for("PLY", name, columns)
        try:
            header = _ply.read_header(path)
            _ply.check_body_size(path, header)
        except ScanFormatError as exc:
            raise _ply_error(exc, path, name) from exc
        n = header.n_vertices
        _check_max(n, max_points, name)
        names = _ply_names(header)
        plan = _plan_labels(names, "property", name, label_property, label_from)
        w, h = header.int_comment("width"), header.int_comment("height")
        size = (w, h) if w is not None and h is not None and w * h == n and n > 0 else None
        has_color = any(all(k in names for k in trio) for trio in _RGB_TRIOS)
        n_labels = None
        if header.fmt == "ascii":
            t = read_points(path, units=units, label_property=label_property, label_from=label_from)
            n_labels = _n_labels(t.labels)
        elif n == 0:
            raise _fail(f"{name} holds 0 points")
        return PointInfo(n, f"ply-{header.fmt}", has_color, plan is not None, n_labels,
                         plan.name if plan else None, size)  # fmt: skip
    if kind == "pcd":
        _no_columns_for("PCD", name, columns)
        ph = _pcd_header(path, name)
        _pcd_check_body(path, ph, name)
        _check_max(ph.points, max_points, name)
        names = ph.names()
        plan = _plan_labels(names, "field", name, label_property, label_from)
        has_color = "rgb" in names or "rgba" in names or any(all(k in names for k in t) for t in _RGB_TRIOS)
        n_labels = None
        if ph.data == "ascii":
            t = read_points(path, units=units, label_property=label_property, label_from=label_from)
            n_labels = _n_labels(t.labels)
        elif ph.points == 0:
            raise _fail(f"{name} holds 0 points")
        size = (ph.width, ph.height) if ph.height > 1 else None
        return PointInfo(ph.points, f"pcd-{ph.data}", has_color, plan is not None, n_labels,
                         plan.name if plan else None, size)  # fmt: skip
    if max_points is not None:
        with open(path, "rb") as fh:
            lines = sum(chunk.count(b"\n") for chunk in iter(lambda: fh.read(1 << 24), b""))
        _check_max(max(lines - 64, 0), max_points, name)  # generous for header and comment lines
    raw = _read_text(path, name, columns)
    plan = _plan_labels(list(raw.columns), raw.kind, name, label_property, label_from)
    t = _finish(raw, name, units, plan)
    _check_max(t.n_rows, max_points, name)
    return PointInfo(t.n_rows, "text", t.rgb is not None, t.labels is not None, _n_labels(t.labels),
                     plan.name if plan else None, None)  # fmt: skip


__all__ = [
    "PointTable", "PointInfo", "LabelRule", "PointsArgumentError", "sniff_points", "read_points",
    "validate_points", "parse_label_from", "parse_columns", "lzf_decompress", "LABEL_CANDIDATES",
    "METRE_DIAGONAL",
]  # fmt: skip
