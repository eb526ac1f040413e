"""dataset.json: the manifest of a dataset directory.

Each command owns one section ("tiles", "pairing", ...) and replaces only that
section, atomically, so commands can be rerun independently.
"""

from __future__ import annotations

import json
from pathlib import Path

from .. import __version__
from ..errors import DatasetError
from .atomic import write_text_atomic

MANIFEST_NAME = "dataset.json"


def manifest_path(dataset: Path) -> Path:
    return Path(dataset) / MANIFEST_NAME


def read_manifest(dataset: Path, required: bool = False) -> dict:
    path = manifest_path(dataset)
    if not path.exists():
        if required:
            raise DatasetError(f"{path} not found: build the dataset first with `gtauav tile MOSAIC {dataset}`")
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc}); rebuild with --overwrite") from exc


def write_manifest(dataset: Path, manifest: dict) -> None:
    manifest = dict(manifest)
    manifest["format"] = "gtauav-dataset"
    manifest["tool_version"] = __version__
    write_text_atomic(manifest_path(dataset), json.dumps(manifest, indent=2, sort_keys=False) + "\n")


def update_section(dataset: Path, section: str, value: dict | None, **top_level) -> dict:
    """Replace one section (None removes it) and any top-level keys; return the new manifest."""
    manifest = read_manifest(dataset)
    if value is None:
        manifest.pop(section, None)
    else:
        manifest[section] = value
    manifest.update(top_level)
    write_manifest(dataset, manifest)
    return manifest
