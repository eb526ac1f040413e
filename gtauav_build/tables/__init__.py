"""Arrow tables on disk: atomic writes, GeoParquet metadata, the dataset manifest."""
