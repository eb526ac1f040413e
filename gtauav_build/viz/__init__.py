"""Pictures of a dataset: the map with footprints, one query with its tiles, statistics."""
