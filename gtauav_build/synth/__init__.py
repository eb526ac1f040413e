"""Synthetic data: procedural orthomosaics, seeded poses, drone views rendered from any orthomosaic, the demo."""
