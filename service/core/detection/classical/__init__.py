"""Classical leaf instance segmentation: colour + organized 3D cloud, no learned weights."""

from service.core.detection.classical.detector import (
    CLASSICAL_VERSION,
    ClassicalDetector,
    ClassicalParams,
    _axes_2d,
    _end_taper,
    _off_surface_trimmed,
    _rejoin_fragments,
    _split_touching,
    _surface_edges,
    _without_far_chunks,
    vegetation_mask,
)

__all__ = ["CLASSICAL_VERSION", "ClassicalDetector", "ClassicalParams", "vegetation_mask"]
__all__ += ["_axes_2d", "_end_taper", "_off_surface_trimmed", "_rejoin_fragments", "_split_touching"]
__all__ += ["_surface_edges", "_without_far_chunks"]
