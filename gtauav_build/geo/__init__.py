"""Geometry on the ground: CRS handling, the camera model, footprints."""
