"""Metre-level localization: retrieval refined by matching drone views against their top tiles."""
