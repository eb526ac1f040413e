"""Interoperability with other datasets' formats (GTA-UAV / Game4Loc, ...)."""
