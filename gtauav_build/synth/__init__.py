"""Synthetic data: procedural orthomosaics (and, later, poses and drone views)."""
