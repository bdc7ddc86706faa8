"""Classical leaf instance segmentation: colour + organized 3D cloud, no learned weights.

The stages, on a downscaled working image (masks upsampled and refined at full resolution), by module:

1. ``vegetation``: excess green ``2g - r - b`` on chromaticity plus an HSV hue/saturation/value gate;
   an opening with a disk of about the stem width removes stems and petioles, the leaves' edges and
   short tips come back by a conditional dilation;
2. ``boundaries`` (with the organized cloud): depth jumps and smoothed-normal jumps between neighbours
   cut the vegetation mask, which separates overlapping leaves at different heights; so do seams of
   missing points between two surfaces; a flying pixel on a thin region's outline cuts nothing;
3. ``split``: touching leaves at the same height, split by a marker watershed of the distance
   transform where the neck is narrow for the smaller leaf, or shallower but between two surfaces
   (planes or brightness differing along the boundary); boundary pixels go to the nearest region;
4. ``regions``: per region, an opening scaled to its half-width strips attached stem stubs, its tips
   come back; stem pieces are rejected by their 3D shape (or 2D without a cloud), branched pieces by
   compactness; small regions are kept only as young leaflets; small rejected pieces on a kept
   region's surface rejoin it;
5. ``surface``: what sticks out of a region's leaf surface is cut; at full resolution, pieces of a mask
   whose points lie far from the instance (another surface at its boundary) go;
6. ``detector``: :class:`ClassicalDetector` runs the stages, upsamples the regions, cuts them to the
   full-resolution vegetation and ends with :func:`service.core.detection.postprocess.postprocess`.

``params``: one frozen dataclass per stage, nested in :class:`ClassicalParams`; ``shape``: 2D/3D shape
measures the stages share.
"""

from .detector import CLASSICAL_VERSION, ClassicalDetector
from .params import (
    BoundaryParams,
    ClassicalParams,
    OpeningParams,
    RegionParams,
    RejoinParams,
    SplitParams,
    StemPieceParams,
    SurfaceParams,
    TipParams,
    VegetationParams,
)
from .vegetation import vegetation_mask

__all__ = [
    "CLASSICAL_VERSION",
    "BoundaryParams",
    "ClassicalDetector",
    "ClassicalParams",
    "OpeningParams",
    "RegionParams",
    "RejoinParams",
    "SplitParams",
    "StemPieceParams",
    "SurfaceParams",
    "TipParams",
    "VegetationParams",
    "vegetation_mask",
]
