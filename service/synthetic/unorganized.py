"""Unorganized labelled clouds from simulated scans: what a user with a labelled point cloud has.

* :func:`labelled_points` - a scan's valid points (WORLD frame, mm, noise included) with each point's
  leaf label from the scan's true label image (0 = not a leaf).
* :func:`voxel_grid` - the centres of the occupied voxels of a regular grid (as a volumetric
  reconstruction gives), each with the majority label of its points.
* :func:`render_views` / :func:`multiview_points` - several viewpoints of one plant state stitched into
  one cloud, each view after the first displaced by a small random rigid transform (the double surfaces
  of a stitched scan); labels made consistent across views (one label per leaf id).
* :func:`label_truth` - the truth per label, taken from the scan's truth (``render_scan`` /
  :func:`service.synthetic.truth.leaf_truth`), plus the 3D area of the surface as it stands.
* :func:`write_unorganized` - per scan ``cloud_labelled.ply`` (x y z float mm, red green blue uchar,
  ``int label``), ``cloud_labelled_voxel4.ply`` (the same through :func:`voxel_grid`, 4 mm) and
  ``truth_unorganized.json``.

Pure numpy (no open3d). Deterministic: the same inputs (and seed) give the same arrays and bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import SimConfig
from .geometry import LeafletGeometry, rotation_matrix
from .plant import PlantState
from .render import SimScan

FRAME_COMMENT = "frame world z-up mm origin soil centre"
TRUTH_KEYS = ("length_mm", "width_mm", "surface_length_mm", "area_mm2")


# ----------------------------------------------------------------------------------------------
# one view
# ----------------------------------------------------------------------------------------------


def labelled_points(scan: SimScan) -> tuple[np.ndarray, np.ndarray]:
    """The points the camera saw with their true leaf labels.

    Returns (xyz (N, 3) float32 mm, WORLD frame, noise, flying pixels and all; labels (N,) int32: the
    label of the point's pixel in ``scan.labels``, 0 = not a leaf). N = number of valid pixels; order:
    row-major pixel order of the organized cloud.
    """
    valid = scan.cloud.valid
    xyz = np.ascontiguousarray(scan.cloud.xyz[valid], dtype=np.float32)
    labels = scan.labels[valid].astype(np.int32)
    return xyz, labels


def labelled_rgb(scan: SimScan) -> np.ndarray:
    """(N, 3) uint8 colours of :func:`labelled_points` (same order)."""
    return np.ascontiguousarray(scan.image[scan.cloud.valid], dtype=np.uint8)


def voxel_grid(
    xyz: np.ndarray,
    labels: np.ndarray,
    *,
    voxel_mm: float,
    rgb: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Occupied voxels of the regular grid of pitch ``voxel_mm`` anchored at the world origin.

    xyz : (N, 3) float mm (non-finite rows are ignored); labels : (N,) int; rgb : optional (N, 3) uint8.
    Voxel (i, j, k) covers [i v, (i + 1) v) x ... ; its centre is ((i + 0.5) v, (j + 0.5) v, (k + 0.5) v).
    Returns (centres (M, 3) float64 mm, labels (M,) int32 = the most frequent label of the voxel's points,
    ties to the lower label, rgb (M, 3) uint8 = rounded mean colour, or None). Voxels are sorted by
    (i, j, k): deterministic.
    """
    if voxel_mm <= 0:
        raise ValueError("voxel_mm must be > 0")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    labels = np.asarray(labels).reshape(-1).astype(np.int64)
    if len(labels) != len(xyz):
        raise ValueError("xyz and labels differ in length")
    ok = np.isfinite(xyz).all(1)
    xyz, labels = xyz[ok], labels[ok]
    cols = None if rgb is None else np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)[ok]
    if len(xyz) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int32), (None if cols is None else np.zeros((0, 3), np.uint8))
    idx = np.floor(xyz / voxel_mm).astype(np.int64)
    lo = idx.min(0)
    ext = idx.max(0) - lo + 1
    rel = idx - lo
    key = (rel[:, 0] * ext[1] + rel[:, 1]) * ext[2] + rel[:, 2]  # lexicographic (i, j, k)
    vkeys, vox = np.unique(key, return_inverse=True)
    m = len(vkeys)
    # majority label: count (voxel, label) pairs, per voxel the largest count, ties to the lower label
    lab_vals, lab = np.unique(labels, return_inverse=True)
    nl = len(lab_vals)
    pkeys, pcount = np.unique(vox * nl + lab, return_counts=True)
    pv, pl = pkeys // nl, pkeys % nl
    order = np.lexsort((pl, -pcount, pv))
    first = order[np.r_[True, pv[order][1:] != pv[order][:-1]]]
    vlab = np.empty(m, dtype=np.int32)
    vlab[pv[first]] = lab_vals[pl[first]]
    r = vkeys
    k_ = r % ext[2]
    r = r // ext[2]
    j_ = r % ext[1]
    i_ = r // ext[1]
    centres = (np.stack([i_, j_, k_], 1) + lo + 0.5) * voxel_mm
    vrgb = None
    if cols is not None:
        n = np.bincount(vox, minlength=m)
        mean = np.stack([np.bincount(vox, weights=cols[:, c], minlength=m) for c in range(3)], 1) / n[:, None]
        vrgb = np.clip(np.round(mean), 0, 255).astype(np.uint8)
    return centres, vlab, vrgb


# ----------------------------------------------------------------------------------------------
# truth
# ----------------------------------------------------------------------------------------------


def surface_area_mm2(geometry: LeafletGeometry, nu: int = 800, nv: int = 81) -> float:
    """3D area of the serrated leaflet surface as it stands (fine triangulation of its parameter grid).

    The flattened ``area_mm2`` of the truth is the leaf's true one-sided area; this is the area of the
    deformed surface (puckering, bend x cup), 0.2-0.9 % larger on the season's leaflets.
    """
    u = np.linspace(0.0, 1.0, nu)
    keep = geometry.serration_keep(u)
    v = np.linspace(-1.0, 1.0, nv)[None, :] * keep[:, None]
    p = geometry.world_points(np.repeat(u[:, None], nv, 1), v)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    t1 = np.linalg.norm(np.cross(b - a, c - a), axis=-1)
    t2 = np.linalg.norm(np.cross(c - a, d - a), axis=-1)
    return float(0.5 * (t1.sum() + t2.sum()))


def label_truth(scan: SimScan, state: PlantState | None = None) -> dict[int, dict[str, Any]]:
    """Truth per leaf label of ``scan`` (every label present in ``scan.labels``).

    label -> {leaf_id, length_mm, width_mm, surface_length_mm, area_mm2 (flattened: the leaf's true
    one-sided area), visible_fraction, border (the leaf touches the image border or extends beyond it:
    the truth's ``truncated``), visible_pixels, n_valid_points}, all copied from ``scan.truth["leaves"]``.
    With ``state`` (the rendered :class:`PlantState`) also ``surface_area_mm2`` (see
    :func:`surface_area_mm2`).
    """
    geoms = {lf.leaf_id: lf.geometry for lf in state.leaves} if state is not None else {}
    out: dict[int, dict[str, Any]] = {}
    for d in scan.truth["leaves"]:
        t: dict[str, Any] = {"leaf_id": d["leaf_id"]}
        t.update({k: d[k] for k in TRUTH_KEYS})
        t["visible_fraction"] = d["visible_fraction"]
        t["border"] = bool(d["truncated"])
        t["visible_pixels"] = d["visible_pixels"]
        t["n_valid_points"] = d["n_valid_points"]
        if d["leaf_id"] in geoms:
            t["surface_area_mm2"] = round(surface_area_mm2(geoms[d["leaf_id"]]), 2)
        out[int(d["label"])] = t
    return dict(sorted(out.items()))


# ----------------------------------------------------------------------------------------------
# several views
# ----------------------------------------------------------------------------------------------


def view_seed_offset(azimuth_deg: float, elevation_deg: float) -> int:
    """Render-seed offset of a viewpoint: 0 for the simulator's own camera, else a pure function of the
    viewpoint (the same rule as bench/alerts_pipeline.py ``--views``)."""
    if (azimuth_deg, elevation_deg) == (SimConfig.azimuth_deg, SimConfig.elevation_deg):
        return 0
    return int(1000 * (azimuth_deg + 360) + elevation_deg)


def render_views(
    state: PlantState,
    config: SimConfig,
    views: Sequence[tuple[float, float]],
    *,
    seed: int,
) -> list[SimScan]:
    """Render ``state`` from each (azimuth_deg, elevation_deg) viewpoint (degrees: where the camera
    stands seen from the plant, and its elevation), the robot's nominal pose there with its own pose
    jitter, as bench/alerts_pipeline.py ``--views`` does. Render seed: ``seed + view_seed_offset``."""
    from .render import render_scan

    return [
        render_scan(
            state, config.replace(azimuth_deg=az, elevation_deg=el), seed=seed + view_seed_offset(az, el)
        )
        for az, el in views
    ]


@dataclass
class MultiviewCloud:
    """Labelled points of several views stitched into one cloud (WORLD frame, mm).

    xyz : (N, 3) float32 mm; labels : (N,) int32 (0 = not a leaf; one label per leaf id across views);
    rgb : (N, 3) uint8; view : (N,) int16 index of the view each point comes from.
    transforms : (V, 4, 4) the rigid misalignment applied to each view's points (identity for view 0):
    p' = T[:3, :3] p + T[:3, 3].
    label_to_leaf_id : label -> leaf id. truth : label -> truth (see :func:`multiview_points`).
    """

    xyz: np.ndarray
    labels: np.ndarray
    rgb: np.ndarray
    view: np.ndarray
    transforms: np.ndarray
    label_to_leaf_id: dict[int, str]
    truth: dict[int, dict[str, Any]] = field(default_factory=dict)


def misalignment(centre: np.ndarray, misalign_mm: float, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) random rigid transform: rotation by ``misalign_mm / 200`` rad about a random axis through
    ``centre`` followed by a translation of length exactly ``misalign_mm`` in a random direction (so the
    point at ``centre`` moves by ``misalign_mm``, a point 200 mm from it by up to about twice that)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    rot = rotation_matrix(axis, misalign_mm / 200.0)
    c = np.asarray(centre, dtype=float)
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = c - rot @ c + misalign_mm * direction
    return t


def multiview_points(scan_views: Sequence[SimScan], *, misalign_mm: float, seed: int) -> MultiviewCloud:
    """Stitch the labelled points of several views of the same plant into one cloud.

    scan_views : scans of one plant state (e.g. from :func:`render_views`); each view keeps its own
    noise. Views after the first are moved by :func:`misalignment` (rotation about the centroid of that
    view's leaf points, or of all its points when it sees no leaf), drawn from ``seed``. Labels: the first view's labels are kept, leaves first seen in
    a later view get the next free labels (in leaf-id order), so a leaf has one label in the cloud.

    truth : label -> {leaf_id, length_mm, width_mm, surface_length_mm, area_mm2, visible_fraction (the
    largest of the views': the union's is not known exactly), border (truncated in every view that
    sees the leaf), views (indices of the views that see it), n_points}.
    """
    if not scan_views:
        raise ValueError("no views")
    rng = np.random.default_rng(seed)
    leaf_label: dict[str, int] = {}
    for s in scan_views:
        new = sorted(lid for lid in s.truth["label_to_leaf_id"].values() if lid not in leaf_label)
        if not leaf_label:  # the first view keeps its labels
            leaf_label = {lid: int(lab) for lab, lid in s.truth["label_to_leaf_id"].items()}
            continue
        nxt = max(leaf_label.values(), default=0) + 1
        for lid in new:
            leaf_label[lid] = nxt
            nxt += 1
    xyzs, labs, cols, views, tfs = [], [], [], [], []
    truth: dict[int, dict[str, Any]] = {}
    for vi, s in enumerate(scan_views):
        xyz, lab = labelled_points(s)
        remap = np.zeros(int(s.labels.max(initial=0)) + 1, dtype=np.int32)
        for k, lid in s.truth["label_to_leaf_id"].items():
            remap[int(k)] = leaf_label[lid]
        lab = remap[lab]
        tf = np.eye(4)
        if vi > 0:
            pivot = xyz[lab > 0] if (lab > 0).any() else xyz
            tf = misalignment(pivot.astype(float).mean(0), misalign_mm, rng)
            xyz = (xyz.astype(float) @ tf[:3, :3].T + tf[:3, 3]).astype(np.float32)
        xyzs.append(xyz)
        labs.append(lab)
        cols.append(labelled_rgb(s))
        views.append(np.full(len(xyz), vi, dtype=np.int16))
        tfs.append(tf)
        for d in s.truth["leaves"]:
            label = leaf_label[d["leaf_id"]]
            t = truth.get(label)
            if t is None:
                t = {"leaf_id": d["leaf_id"], **{k: d[k] for k in TRUTH_KEYS}}
                t.update({"visible_fraction": 0.0, "border": True, "views": []})
                truth[label] = t
            t["visible_fraction"] = max(t["visible_fraction"], d["visible_fraction"])
            t["border"] = t["border"] and bool(d["truncated"])
            t["views"].append(vi)
    labels = np.concatenate(labs)
    counts = np.bincount(labels, minlength=max(truth, default=0) + 1)
    for label, t in truth.items():
        t["n_points"] = int(counts[label])
    return MultiviewCloud(
        xyz=np.concatenate(xyzs),
        labels=labels,
        rgb=np.concatenate(cols),
        view=np.concatenate(views),
        transforms=np.stack(tfs),
        label_to_leaf_id={v: k for k, v in sorted(leaf_label.items(), key=lambda kv: kv[1])},
        truth=dict(sorted(truth.items())),
    )


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------


def write_labelled_ply(path: str | Path, xyz: np.ndarray, labels: np.ndarray, rgb: np.ndarray | None) -> None:
    """Binary little-endian PLY: float x y z (mm), uchar red green blue, ``int label``; unorganized (no
    width/height comments), one frame comment."""
    from .export import write_ply

    write_ply(
        path,
        xyz,
        rgb,
        organized=False,
        comments=(FRAME_COMMENT,),
        extra={"label": np.asarray(labels, dtype=np.int32)},
    )


def _counts(labels: np.ndarray) -> dict[int, int]:
    u, c = np.unique(labels[labels > 0], return_counts=True)
    return {int(a): int(b) for a, b in zip(u, c, strict=True)}


def write_unorganized(
    scan: SimScan,
    out_dir: str | Path,
    *,
    state: PlantState | None = None,
    voxel_mm: float = 4.0,
) -> dict[str, str]:
    """Write ``cloud_labelled.ply``, ``cloud_labelled_voxel<v>.ply`` and ``truth_unorganized.json`` in
    the scan's folder ``out_dir/<plant_id>/week_<ww>/``; returns kind -> path relative to ``out_dir``.

    truth_unorganized.json: {plant_id, week, frame, voxel_mm, clouds: {file: {n_points, ...}}, labels:
    {"<label>": label_truth + n_points (points of the labelled cloud) + n_voxels (voxels of the voxel
    cloud with that majority label)}}.
    """
    from .export import _json_dump, scan_dir

    root = Path(out_dir)
    rel = scan_dir(scan)
    (root / rel).mkdir(parents=True, exist_ok=True)
    tag = f"{voxel_mm:g}".replace(".", "p")
    files = {
        "cloud_labelled": f"{rel}/cloud_labelled.ply",
        "cloud_labelled_voxel": f"{rel}/cloud_labelled_voxel{tag}.ply",
        "truth_unorganized": f"{rel}/truth_unorganized.json",
    }
    xyz, labels = labelled_points(scan)
    rgb = labelled_rgb(scan)
    write_labelled_ply(root / files["cloud_labelled"], xyz, labels, rgb)
    vx, vl, vc = voxel_grid(xyz, labels, voxel_mm=voxel_mm, rgb=rgb)
    write_labelled_ply(root / files["cloud_labelled_voxel"], vx, vl, vc)
    n_pts, n_vox = _counts(labels), _counts(vl)
    per_label = label_truth(scan, state)
    for label, t in per_label.items():
        t["n_points"] = n_pts.get(label, 0)
        t["n_voxels"] = n_vox.get(label, 0)
    truth = {
        "plant_id": scan.plant_id,
        "week": int(scan.week),
        "frame": scan.truth["frame"],
        "voxel_mm": float(voxel_mm),
        "clouds": {
            Path(files["cloud_labelled"]).name: {"n_points": len(xyz), "kind": "camera points"},
            Path(files["cloud_labelled_voxel"]).name: {
                "n_points": len(vx),
                "kind": f"centres of occupied {voxel_mm:g} mm voxels, majority label",
            },
        },
        "labels": {str(k): v for k, v in per_label.items()},
    }
    _json_dump(truth, root / files["truth_unorganized"])
    return files
