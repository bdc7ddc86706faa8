"""Scan readers: PLY / depth PNG + camera + image -> ``ScanCloud``; masks / COCO -> label image.

Inputs accepted by ``load_scan``:

1. Organized PLY (binary LE/BE or ASCII): W*H vertices in row-major order with float x y z and
   optional uchar red green blue. W and H come from ``comment width W`` / ``comment height H`` (or
   ``obj_info``), else from the image size, else from the camera JSON, whichever has W*H == N.
   NaN or (0, 0, 0) marks a missing pixel.
2. Unorganized PLY + camera JSON: points are projected with the camera (world->camera = inv(pose))
   into its W x H grid with a z-buffer (nearest point wins).
3. Depth PNG (16-bit, mm, 0 = missing) + camera JSON (+ image): back-projected through the camera.

``units="m"`` multiplies cloud coordinates by 1000 (camera JSON and depth PNGs are always mm).
rgb comes from the image when given (PNG/JPEG; must be W x H) else from the PLY colours.
Every inconsistency raises ``ScanFormatError`` with ``field`` naming the input at fault.

Labels: ``load_labels`` reads a 16-bit PNG (see ``images.read_label_png``) or COCO JSON (label i+1 for
the i-th annotation by id, see ``coco``). ``ply_point_labels`` reads a per-point ``instance``,
``label`` or ``class`` property; ``load_scan_with_point_labels`` turns it into a label image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from service.adapters import images as _images
from service.adapters.camera import backproject_depth, load_camera, organize
from service.adapters.errors import ScanFormatError
from service.adapters.ply import PlyHeader, check_body_size, read_header, read_vertices
from service.core.types import CameraModel, ScanCloud

if TYPE_CHECKING:
    from service.adapters.points import PointTable

PathLike = str | os.PathLike[str]
LABEL_PROPERTIES = ("instance", "label", "class")
_SCALE = {"mm": 1.0, "m": 1000.0}


@dataclass(frozen=True)
class CloudInfo:
    """Result of the cheap header + size check of a PLY upload."""

    n_points: int
    organized: bool | None  # True: width/height comments match N; None: unknown without image/camera
    width: int | None
    height: int | None
    has_color: bool
    fmt: str  # "ascii" | "binary_little_endian" | "binary_big_endian"


def _scale(units: str) -> float:
    if units == "auto":  # camera clouds are in mm (the upload contract); detection is for point tables
        return 1.0
    if units not in _SCALE:
        raise ValueError(f"units must be 'mm' or 'm', not {units!r}")
    return _SCALE[units]


def _declared_size(header: PlyHeader) -> tuple[int | None, int | None]:
    return header.int_comment("width"), header.int_comment("height")


def validate_cloud(path: PathLike) -> CloudInfo:
    """Header + file-size check of a PLY (no body parsing). Raises ScanFormatError(field="cloud")."""
    header = read_header(path)
    check_body_size(path, header)
    v = header.element("vertex")
    assert v is not None
    names = {p.name for p in v.properties}
    for p in v.properties:
        if p.name in ("x", "y", "z") and not p.dtype.startswith("f"):
            raise ScanFormatError(
                f"cloud: vertex property {p.name} must be float, not {p.dtype}", field="cloud"
            )
    w, h = _declared_size(header)
    organized: bool | None = None
    if w is not None and h is not None:
        if w * h != v.count:
            raise ScanFormatError(
                f"cloud: header says {w}x{h} = {w * h} pixels but declares {v.count} vertices", field="cloud"
            )
        organized = True
    return CloudInfo(
        n_points=v.count, organized=organized, width=w, height=h,
        has_color={"red", "green", "blue"} <= names, fmt=header.fmt,
    )  # fmt: skip


def validate_image(path: PathLike) -> tuple[int, int]:
    """(width, height) of a PNG/JPEG, checked without decoding it in full (header + data integrity);
    raises ScanFormatError(field="image")."""
    return _images.image_size(path, field="image")


def validate_masks(path: PathLike) -> tuple[int, int]:
    """(width, height) of a label PNG, checked without decoding it (header, mode, data integrity);
    accepts exactly what ``load_labels`` reads. Raises ScanFormatError(field="masks")."""
    return _images.label_image_size(path)


def validate_depth(path: PathLike) -> tuple[int, int]:
    """(width, height) of a 16-bit depth PNG, checked without decoding it; accepts exactly what
    ``load_scan`` reads. Raises ScanFormatError(field="depth")."""
    return _images.depth_image_size(path)


def validate_camera(path: PathLike) -> CameraModel:
    return load_camera(path)


def _rgb_from_image(image_path: PathLike, w: int, h: int) -> np.ndarray:
    rgb = _images.read_image(image_path)
    if rgb.shape[:2] != (h, w):
        raise ScanFormatError(
            f"image: image is {rgb.shape[1]}x{rgb.shape[0]} but the cloud is {w}x{h}", field="image"
        )
    return rgb


def _mark_missing(xyz: np.ndarray) -> np.ndarray:
    """NaN rows where a point is (0, 0, 0) or has a non-finite coordinate (in place)."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    bad = (x == 0) & (y == 0) & (z == 0)
    bad |= ~np.isfinite(x + y + z)
    if bad.any():
        xyz[bad] = np.nan
    return xyz


def _grid_size(
    n: int, header: PlyHeader, image_path: PathLike | None, camera: CameraModel | None
) -> tuple[int, int] | None:
    w, h = _declared_size(header)
    if w is not None and h is not None:
        if w * h != n:
            raise ScanFormatError(
                f"cloud: header says {w}x{h} = {w * h} pixels but has {n} vertices", field="cloud"
            )
        return w, h
    if image_path is not None:
        iw, ih = validate_image(image_path)
        if iw * ih == n:
            return iw, ih
    if camera is not None and camera.width * camera.height == n:
        return camera.width, camera.height
    return None


def _load_cloud_arrays(
    cloud_path: PathLike, *, image_path: PathLike | None, camera: CameraModel | None, units: str,
    want_labels: str | None = None,
) -> tuple[ScanCloud, np.ndarray | None]:  # fmt: skip
    if cloud_format(cloud_path) != "ply":
        return _load_table_with_camera(cloud_path, image_path=image_path, camera=camera, units=units,
                                       want_labels=want_labels)  # fmt: skip
    scale = _scale(units)
    verts = read_vertices(cloud_path)
    assert verts.header is not None
    xyz = verts.xyz if scale == 1.0 else verts.xyz * np.float32(scale)
    if xyz is verts.xyz:
        xyz = xyz.copy() if not xyz.flags.writeable else xyz
    xyz = _mark_missing(xyz)
    n = xyz.shape[0]
    point_labels = None
    if want_labels is not None:
        point_labels = _point_labels_from_props(verts.props, want_labels)
    size = _grid_size(n, verts.header, image_path, camera)
    if size is not None:
        w, h = size
        grid = xyz.reshape(h, w, 3)
        rgb = verts.rgb.reshape(h, w, 3) if verts.rgb is not None else None
        if image_path is not None:
            rgb = _rgb_from_image(image_path, w, h)
        if camera is not None and (camera.width, camera.height) != (w, h):
            raise ScanFormatError(
                f"camera: camera is {camera.width}x{camera.height} but the cloud is {w}x{h}", field="camera"
            )
        lab = point_labels.reshape(h, w) if point_labels is not None else None
        return ScanCloud(xyz=grid, rgb=rgb, camera=camera), lab
    if camera is None:
        raise ScanFormatError(
            f"camera: the cloud has {n} points that do not form an image grid (no width/height comment "
            "and no matching image); an unorganized cloud needs a camera JSON",
            field="camera",
        )
    finite = np.isfinite(xyz).all(axis=1)
    extra: list[np.ndarray] = []
    if verts.rgb is not None:
        extra.append(verts.rgb[finite])
    if point_labels is not None:
        extra.append(point_labels[finite])
    grid, gridded, _index = organize(camera, xyz[finite], *extra)
    rgb = gridded[0] if verts.rgb is not None else None
    lab = gridded[-1] if point_labels is not None else None
    if image_path is not None:
        rgb = _rgb_from_image(image_path, camera.width, camera.height)
    return ScanCloud(xyz=grid, rgb=rgb, camera=camera), lab


def cloud_format(path: PathLike) -> str:
    """'ply', 'pcd' or 'text' from the file's first bytes (ScanFormatError(field='cloud') otherwise)."""
    from service.adapters.points import sniff_points

    return sniff_points(path)


def read_cloud_points(path: PathLike, *, units: str = "auto", options: dict | None = None) -> PointTable:
    """An unorganized cloud of any format with its per-point leaf labels (``points.read_points``);
    ``options``: the upload's / CLI's ``columns``, ``label_property`` and ``label_from`` (``"all"``: the
    whole file is one leaf, as single-leaf data sets store them)."""
    from service.adapters.points import read_points

    o = options or {}
    whole = (o.get("label_from") or "").strip().lower() == "all"  # a file holding one segmented leaf
    table = read_points(
        path, units=None if units in (None, "auto") else units, columns=o.get("columns"),
        label_property=None if whole else o.get("label_property"), label_from=None if whole else o.get("label_from"),
    )  # fmt: skip
    if whole:
        from dataclasses import replace

        table = replace(table, labels=np.ones(table.xyz.shape[0], np.int64), label_source="every point (label_from all)")
    return table


def has_grid(cloud_path: PathLike, *, image_path: PathLike | None = None, camera: CameraModel | None = None) -> bool:
    """Whether the cloud is organized (a PLY whose width/height comments, image or camera make a W x H
    grid) or a camera projects it: False means a bare unorganized cloud (measured from its labels)."""
    if camera is not None:
        return True
    if cloud_format(cloud_path) != "ply":
        return False
    header = read_header(cloud_path)
    return _grid_size(header.n_vertices, header, image_path, None) is not None


def _load_table_with_camera(
    cloud_path: PathLike, *, image_path: PathLike | None, camera: CameraModel | None, units: str,
    want_labels: str | None,
) -> tuple[ScanCloud, np.ndarray | None]:  # fmt: skip
    """A PCD or text cloud projected with the camera into its grid (as an unorganized PLY)."""
    if camera is None:
        raise ScanFormatError(
            "camera: a PCD or text cloud has no image grid; give a camera JSON to project it, or per-point "
            "leaf labels to measure it directly", field="camera",
        )  # fmt: skip
    opts = {} if want_labels in (None, "auto") else {"label_property": want_labels}
    table = read_cloud_points(cloud_path, units=units, options=opts)
    extra: list[np.ndarray] = []
    if table.rgb is not None:
        extra.append(table.rgb)
    if want_labels is not None and table.labels is not None:
        extra.append(table.labels.astype(np.int32))
    grid, gridded, _index = organize(camera, table.xyz.astype(np.float32), *extra)
    rgb = gridded[0] if table.rgb is not None else None
    lab = gridded[-1] if want_labels is not None and table.labels is not None else None
    if image_path is not None:
        rgb = _rgb_from_image(image_path, camera.width, camera.height)
    return ScanCloud(xyz=grid, rgb=rgb, camera=camera), lab


def load_scan(
    cloud_path: PathLike | None,
    *,
    image_path: PathLike | None = None,
    depth_path: PathLike | None = None,
    camera_path: PathLike | None = None,
    units: str = "mm",
) -> ScanCloud:
    """Read one scan into an organized ``ScanCloud`` (xyz in mm). See the module docstring."""
    camera = load_camera(camera_path) if camera_path is not None else None
    if cloud_path is not None:
        if depth_path is not None:
            raise ScanFormatError("depth: give either a cloud or a depth image, not both", field="depth")
        cloud, _ = _load_cloud_arrays(cloud_path, image_path=image_path, camera=camera, units=units)
        return cloud
    if depth_path is None:
        raise ScanFormatError("cloud: no point cloud and no depth image given", field="cloud")
    if camera is None:
        raise ScanFormatError(
            "camera: a depth image needs a camera JSON to be turned into points", field="camera"
        )
    depth = _images.read_depth_png(depth_path)
    if depth.shape != (camera.height, camera.width):
        raise ScanFormatError(
            f"depth: depth image is {depth.shape[1]}x{depth.shape[0]} but the camera is "
            f"{camera.width}x{camera.height}",
            field="depth",
        )
    xyz = backproject_depth(camera, depth)
    rgb = _rgb_from_image(image_path, camera.width, camera.height) if image_path is not None else None
    return ScanCloud(xyz=xyz, rgb=rgb, camera=camera)


def load_labels(
    masks_path: PathLike | None = None,
    *,
    coco_path: PathLike | None = None,
    height: int,
    width: int,
    coco_image: str | int | None = None,
) -> np.ndarray:
    """(H, W) int32 instance labels (0 = background) from a label PNG or a COCO JSON file.

    COCO: the i-th annotation of the image (sorted by annotation id) gets label i + 1.
    """
    if (masks_path is None) == (coco_path is None):
        raise ValueError("give exactly one of masks_path and coco_path")
    if masks_path is not None:
        labels = _images.read_label_png(masks_path)
        if labels.shape != (height, width):
            raise ScanFormatError(
                f"masks: masks are {labels.shape[1]}x{labels.shape[0]} but the scan is {width}x{height}",
                field="masks",
            )
        return labels
    from service.adapters.coco import coco_labels

    assert coco_path is not None
    labels, _ids = coco_labels(coco_path, height=height, width=width, image=coco_image)
    return labels


def _point_labels_from_props(props: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    if name != "auto":
        return props[name].astype(np.int32) if name in props else None
    for k in LABEL_PROPERTIES:
        if k in props:
            return props[k].astype(np.int32)
    return None


def ply_point_labels(path: PathLike, *, name: str = "auto") -> np.ndarray | None:
    """(N,) int32 per-point labels from a vertex property ``instance``, ``label`` or ``class`` (first
    found, or the given ``name``); None when the PLY has none."""
    return _point_labels_from_props(read_vertices(path).props, name)


def load_scan_with_point_labels(
    cloud_path: PathLike,
    *,
    image_path: PathLike | None = None,
    camera_path: PathLike | None = None,
    units: str = "mm",
    label_property: str = "auto",
) -> tuple[ScanCloud, np.ndarray]:
    """Scan + (H, W) int32 label image made from per-point labels (organized: reshaped; unorganized:
    projected with the camera's z-buffer, empty pixels 0). Raises ScanFormatError(field="cloud") when
    the PLY has no label property."""
    camera = load_camera(camera_path) if camera_path is not None else None
    cloud, labels = _load_cloud_arrays(
        cloud_path, image_path=image_path, camera=camera, units=units, want_labels=label_property
    )
    if labels is None:
        raise ScanFormatError(
            f"cloud: PLY has no per-point label property (looked for {', '.join(LABEL_PROPERTIES)})",
            field="cloud",
        )
    return cloud, labels.astype(np.int32)


def load_points_text(path: PathLike, *, units: str = "mm", min_columns: int = 3) -> np.ndarray:
    """(N, K) float64 table from a comma- or whitespace-separated text point file (x y z first, scaled
    to mm). Used for the shared single-leaf and TomatoPGT files."""
    import pandas as pd

    scale = _scale(units)
    p = Path(path)
    try:
        with open(p) as fh:
            first = fh.readline()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScanFormatError(f"cloud: cannot read {p}: {exc}", field="cloud") from exc
    sep = "," if "," in first else r"\s+"
    try:
        table = pd.read_csv(p, sep=sep, header=None, engine="c", dtype=np.float64).to_numpy()
    except (ValueError, pd.errors.ParserError) as exc:
        raise ScanFormatError(f"cloud: cannot parse {p.name} as a point table: {exc}", field="cloud") from exc
    if table.ndim != 2 or table.shape[1] < min_columns:
        raise ScanFormatError(f"cloud: {p.name} has fewer than {min_columns} columns", field="cloud")
    table[:, :3] *= scale
    return table


__all__ = [
    "CloudInfo", "load_scan", "load_labels", "validate_cloud", "validate_image", "validate_masks",
    "validate_depth", "validate_camera", "ply_point_labels", "load_scan_with_point_labels", "load_points_text",
    "check_body_size", "read_header", "Path", "cloud_format", "read_cloud_points", "has_grid",
]  # fmt: skip
