"""Pairing drone footprints with tiles: poses in, IoU, splits, tables out."""
