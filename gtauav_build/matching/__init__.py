"""Matching a drone view against tiles, to metres: the extractors and matchers (registry.py, features.py,
learned.py), the ground warp, the homography and PnP estimates, and `gtauav localize` (run.py, report.py),
which refines a benchmark's retrieval with them. locate/ (index, locate, track) matches through this room."""
