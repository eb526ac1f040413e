"""How a ray's march over a terrain ended: the codes geo/terrain.py, geo/heightfield.py and geo/march_grid.py
share (a module of its own, so the compiled kernels need not import the terrain that calls them)."""

import numpy as np

HIT, LOST, FAR, GRAZING, UP, UNCOVERED, BELOW = range(7)
REASONS = np.array([None, "the footprint leaves the DEM's coverage",
                    "a ray meets the ground farther than --max-range from the camera",
                    "a ray did not meet the ground within the steps allowed (grazing the terrain)",
                    "a ray points above the horizon",
                    "the DEM has no height at the camera's position (outside it, or NaN or nodata there)",
                    "the camera is at or below the ground (DEM)"], dtype=object)
