"""Where a command's jobs run: this process, a local pool, or a Dask cluster (docs/scale-out.md)."""
