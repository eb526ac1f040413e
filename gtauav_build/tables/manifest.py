"""dataset.json: the manifest of a dataset directory.

Each command owns one section ("tiles", "pairing", ...) and replaces only that
section, atomically, so commands can be rerun independently.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path

from ..errors import DatasetError
from ..version import __version__
from .atomic import write_text_atomic
from .schema import MANIFEST, check

MANIFEST_NAME = "dataset.json"


def manifest_path(dataset: Path) -> Path:
    """DATASET/dataset.json."""
    return Path(dataset) / MANIFEST_NAME


def read_manifest(dataset: Path, required: bool = False) -> dict:
    """dataset.json as a dict; {} when absent, unless ``required`` (then a one-line error)."""
    path = manifest_path(dataset)
    if not path.exists():
        if required:
            raise DatasetError(f"{path} not found: build the dataset first with `gtauav tile MOSAIC {dataset}`")
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc}); rebuild with --overwrite") from exc
    check(manifest, MANIFEST, str(path), "the file was edited or damaged: rebuild the dataset with --overwrite")
    return manifest


def write_manifest(dataset: Path, manifest: dict) -> None:
    """Write dataset.json atomically."""
    manifest = dict(manifest)
    manifest["format"] = "gtauav-dataset"
    manifest["tool_version"] = __version__
    write_text_atomic(manifest_path(dataset), json.dumps(manifest, indent=2, sort_keys=False) + "\n")


def update_section(dataset: Path, section: str, value: dict | None, **top_level) -> dict:
    """Replace one section of dataset.json atomically (the low-level writer under begin/commit_section).

    Args:
        dataset: the dataset directory.
        section: the section's name; its value replaces the old one whole.
        value: the new section; None removes it.
        **top_level: top-level keys to set with it (crs_wkt).

    Returns:
        The new manifest.
    """
    manifest = read_manifest(dataset)
    if value is None:
        manifest.pop(section, None)
    else:
        manifest[section] = value
    manifest.update(top_level)
    write_manifest(dataset, manifest)
    return manifest


def file_sha256(path: Path) -> str:
    """SHA-256 of a whole file, read in 1 MB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_stamp(path: Path) -> tuple[int, int]:
    """(size, mtime_ns) of a file, what a record of it keeps to tell it was replaced; (-1, -1) when absent."""
    try:
        st = os.stat(path)
    except OSError:
        return -1, -1
    return st.st_size, st.st_mtime_ns


def file_fingerprint(path: Path, blocks: int = 16, block_size: int = 1 << 16) -> dict:
    """A file's identity, cheap whatever its size.

    Args:
        path: the file.
        blocks: how many evenly spread blocks to hash (first and last included).
        block_size: bytes per block (64 KiB: about 1 MB read in all).

    Returns:
        {"size", "sampled_sha256", "mtime_ns"}: a regenerated mosaic differs in its header and sampled data; the
        mtime is recorded, not compared, so a copy keeps its identity.
    """
    path = Path(path)
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as fh:
        starts = sorted({min(max(0, size - block_size), i * max(0, size - block_size) // max(1, blocks - 1))
                         for i in range(blocks)})
        for start in starts:
            fh.seek(start)
            h.update(fh.read(block_size))
    return {"size": size, "sampled_sha256": h.hexdigest(), "mtime_ns": path.stat().st_mtime_ns}


def require_paired(dataset: Path, manifest: dict | None = None) -> dict:
    """The manifest of a dataset whose tiles and pairs are complete and belong together; else one line saying
    what is wrong and the command that mends it."""
    dataset = Path(dataset)
    manifest = read_manifest(dataset, required=True) if manifest is None else manifest
    tiles, pairing = manifest.get("tiles") or {}, manifest.get("pairing")
    if tiles.get("status") != "complete":
        raise DatasetError(f"{dataset}: tiling is unfinished (interrupted or running); rerun `gtauav tile` to finish it")
    if not pairing:
        raise DatasetError(f"{dataset}: not paired yet; run `gtauav pair {dataset} --poses FILE` first")
    status = pairing.get("status")
    if status == "stale" or pairing.get("tiles_version") != tiles.get("version"):
        why = pairing.get("stale_reason") or "the tiles were rebuilt after pairing"
        fix = pairing.get("stale_fix") or (f"rerun `gtauav pair {dataset} --poses "
                                           f"{pairing.get('arguments', {}).get('poses', 'FILE')} --overwrite`")
        raise DatasetError(f"{dataset}: its pairs are stale ({why}); {fix}")
    if status != "complete":
        raise DatasetError(f"{dataset}: pairing was interrupted; rerun `gtauav pair {dataset} --poses FILE --overwrite`")
    return manifest


def begin_section(dataset: Path, name: str, fields: dict, inputs: dict | None = None, **top_level) -> dict:
    """Mark section ``name`` "in-progress" before its files are replaced, stamped with what it is built on.

    Args:
        dataset: the dataset directory.
        name: the section: "tiles", "pairing" or "import".
        fields: the section's content so far (its arguments, say); ``status`` is set here.
        inputs: key -> input file, each recorded as ``{key}_fingerprint`` (file_fingerprint).
        **top_level: top-level manifest keys to set with it (crs_wkt).

    Returns:
        The section as written. "tiles" keeps ``fields["version"]`` when given (a resumed build) and draws a
        new one otherwise; "pairing" records the tiles' version as ``tiles_version``, so readers refuse the
        pairs once the tiles are rebuilt.

    Raises:
        DatasetError: "pairing" begun on tiles that are not complete.
    """
    section = dict(fields)
    for key, path in (inputs or {}).items():
        section[f"{key}_fingerprint"] = file_fingerprint(path)
    if name == "tiles":
        section["version"] = section.get("version") or uuid.uuid4().hex
    elif name == "pairing":
        tiles = read_manifest(dataset).get("tiles") or {}
        if tiles.get("status") != "complete":
            raise DatasetError(f"{dataset}: tiling is missing or unfinished; run `gtauav tile MOSAIC {dataset}` first")
        section["tiles_version"] = tiles.get("version")
    section["status"] = "in-progress"
    update_section(dataset, name, section, **top_level)
    return section


def commit_section(dataset: Path, name: str, fields: dict | None = None) -> dict:
    """Mark section ``name`` "complete": the section :func:`begin_section` wrote, plus ``fields``.

    Args:
        dataset: the dataset directory.
        name: the section begun.
        fields: what the finished section adds (counts, grid, ...).

    Returns:
        The section as written.

    Raises:
        ValueError: the section is not in progress (a bug in the writer, not bad input).
    """
    section = read_manifest(dataset).get(name) or {}
    if section.get("status") != "in-progress":
        raise ValueError(f"{dataset}: commit_section({name!r}) without begin_section")
    section.update(fields or {}, status="complete")
    update_section(dataset, name, section)
    return section


def mark_stale(dataset: Path, name: str, reason: str, fix: str | None = None) -> None:
    """Mark a section "stale", so readers refuse it and say why.

    Args:
        dataset: the dataset directory.
        name: the section (e.g. "pairing" once its tiles are rebuilt); absent sections are left alone.
        reason: why, as readers will print it.
        fix: what mends it, when it is not rerunning the section's own command as it was.
    """
    section = read_manifest(dataset).get(name)
    if section:
        update_section(dataset, name, {**section, "status": "stale", "stale_reason": reason,
                                       **({"stale_fix": fix} if fix else {})})
