"""Level scanning, the levelling rotation R(h, v) and level images (the level path's first stage).

- :mod:`lvlgpu.levels.rotation`: R(h, v) = R_x(v) @ R_z(h), q = R p, and its batched search.
- :mod:`lvlgpu.levels.scanning`: points per level along an axis and its peaks (plane candidates).
- :mod:`lvlgpu.levels.image`: one level rasterised into depth / colour / count images.
"""

from lvlgpu.levels.image import AXES, IMAGE_AXES, CellMeans, LevelImage, LevelledCloud, level_image, scatter_mean
from lvlgpu.levels.rotation import (RotationFamily, RotationResult, find_rotation, level_points,
                                    rotation_matrix, wrap_h)
from lvlgpu.levels.scanning import Level, find_levels, level_histogram, scan_levels

__all__ = ["AXES", "IMAGE_AXES", "CellMeans", "Level", "LevelImage", "LevelledCloud", "RotationFamily", "RotationResult",
           "find_levels", "find_rotation", "level_histogram", "level_image", "level_points",
           "rotation_matrix", "scan_levels", "scatter_mean", "wrap_h"]
