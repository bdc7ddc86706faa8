"""Plant state at one moment (what the renderer draws) and small hand-made test scenes.

World frame: z up, origin at the centre of the pot's soil surface (soil top = plane z = 0), mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from .geometry import MAT_TARGET, LeafletGeometry, Mesh, euler_xyz, grid_faces


@dataclass(frozen=True)
class PotSpec:
    """A round pot (truncated cone). The soil top is z = 0; the rim is ``rim_mm`` above it."""

    radius_top_mm: float = 65.0
    radius_bottom_mm: float = 50.0
    depth_mm: float = 110.0  # from soil top to the pot bottom (which stands on the bench)
    rim_mm: float = 12.0
    centre: tuple[float, float] = (0.0, 0.0)


@dataclass
class LeafletState:
    """One leaflet (a "leaf" of the service) at one moment."""

    leaf_id: str
    compound_id: str
    geometry: LeafletGeometry
    tint: float = 0.0  # colour variation in [-1, 1] (older leaves darker)
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def length_mm(self) -> float:
        return self.geometry.length_mm


@dataclass
class PlantState:
    """Everything the renderer needs for one plant at one moment, plus its ground truth."""

    plant_id: str
    plant_code: str
    week: int
    captured_at: datetime
    leaves: list[LeafletState]
    stem_path: np.ndarray | None = None  # (K, 3) mm
    stem_radius: np.ndarray | None = None  # (K,) mm
    petioles: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (path, radius)
    pot: PotSpec | None = field(default_factory=PotSpec)
    neighbour_pot: PotSpec | None = field(default_factory=lambda: PotSpec(centre=(230.0, 150.0)))
    background: bool = True  # bench and wall
    props: list[Mesh] = field(default_factory=list)  # extra objects (calibration target)
    events: list[dict[str, Any]] = field(default_factory=list)  # plant-level (pruning, ...)
    plant_index: int = 0

    def height_mm(self) -> float:
        """True plant height: highest point of the plant (stem, petioles, leaflets) above the soil."""
        zs = [0.0]
        if self.stem_path is not None:
            zs.append(float(self.stem_path[:, 2].max()))
        for path, _ in self.petioles:
            zs.append(float(path[:, 2].max()))
        for leaf in self.leaves:
            zs.append(float(leaf.geometry.outline_points(100)[:, 2].max()))
        return max(zs)

    def stem_height_mm(self) -> float:
        return 0.0 if self.stem_path is None else float(self.stem_path[:, 2].max())

    def without(
        self, keep_leaf_ids: set[str] | None = None, *, plant: bool = True, background: bool = True
    ) -> PlantState:
        """A copy keeping only some leaflets (and optionally dropping stem/petioles/pots/background)."""
        leaves = [lf for lf in self.leaves if keep_leaf_ids is None or lf.leaf_id in keep_leaf_ids]
        return PlantState(
            plant_id=self.plant_id,
            plant_code=self.plant_code,
            week=self.week,
            captured_at=self.captured_at,
            leaves=leaves,
            stem_path=self.stem_path if plant else None,
            stem_radius=self.stem_radius if plant else None,
            petioles=self.petioles if plant else [],
            pot=self.pot if background else None,
            neighbour_pot=self.neighbour_pot if background else None,
            background=self.background and background,
            props=self.props,
            events=self.events,
            plant_index=self.plant_index,
        )


def single_leaf_state(
    *,
    length_mm: float = 60.0,
    width_mm: float = 35.0,
    bend: float = 0.0,
    cup: float = 0.0,
    centre_z_mm: float = 0.0,
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    background: bool = False,
) -> PlantState:
    """One leaflet whose midrib midpoint sits at (0, 0, centre_z_mm), adaxial side up (test scene)."""
    frame = euler_xyz(0.0, -np.deg2rad(pitch_deg), np.deg2rad(yaw_deg))
    base = np.array([0.0, 0.0, centre_z_mm]) - frame[:, 0] * length_mm / 2
    geo = LeafletGeometry(length_mm=length_mm, width_mm=width_mm, bend=bend, cup=cup, base=base, frame=frame)
    leaf = LeafletState(leaf_id="P00-L001", compound_id="P00-C01", geometry=geo)
    return PlantState(
        plant_id="P00",
        plant_code="TEST-P00",
        week=0,
        captured_at=datetime(2026, 3, 2, 8, 0, tzinfo=UTC),
        leaves=[leaf],
        pot=PotSpec() if background else None,
        neighbour_pot=None,
        background=background,
    )


def flat_target_state(*, size_mm: float = 200.0, z_mm: float = 0.0) -> PlantState:
    """A flat, matte, square plate in the plane z = z_mm (noise calibration, like the paper's cube face)."""
    n = 2
    g = np.linspace(-size_mm / 2, size_mm / 2, n)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    verts = np.stack([xx.ravel(), yy.ravel(), np.full(n * n, z_mm)], 1)
    # split into a finer grid so no triangle is huge (keeps the rasterizer's bounding boxes small)
    m = 17
    g = np.linspace(-size_mm / 2, size_mm / 2, m)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    verts = np.stack([xx.ravel(), yy.ravel(), np.full(m * m, z_mm)], 1)
    uv = np.stack([xx.ravel(), yy.ravel()], 1) / size_mm
    plate = Mesh(vertices=verts, faces=grid_faces(m, m), uv=uv, material=MAT_TARGET)
    return PlantState(
        plant_id="TARGET",
        plant_code="TARGET",
        week=0,
        captured_at=datetime(2026, 3, 2, 8, 0, tzinfo=UTC),
        leaves=[],
        pot=None,
        neighbour_pot=None,
        background=False,
        props=[plate],
    )
