"""Atomic file writes: write a temporary file beside the target, then rename.

An interrupted run therefore never leaves a half-written file under the final
name; leftovers carry the TMP_SUFFIX marker and are removed by
:func:`remove_stale_temporaries`.
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
import uuid
from pathlib import Path
from typing import Iterator

from ..errors import DatasetError

TMP_MARK = ".part-"
# what temporary_path makes: STEM.part-<8 hex digits>SUFFIX; only such a name is ever cleaned up (a user's
# thesis.part-2.txt in the folder is not ours)
_TEMPORARY = re.compile(rf"^.+{re.escape(TMP_MARK)}[0-9a-f]{{8}}(\.[^.]+)?$")


def temporary_path(target: Path) -> Path:
    """A unique temporary name in the target's folder, keeping the suffix (encoders look at it)."""
    target = Path(target)
    return target.with_name(f"{target.stem}{TMP_MARK}{uuid.uuid4().hex[:8]}{target.suffix}")


@contextlib.contextmanager
def atomic_path(target: Path) -> Iterator[Path]:
    """Yield a temporary path; on success it is renamed onto ``target``, on error removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_bytes_atomic(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` through a temporary file and a rename."""
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def write_text_atomic(target: Path, text: str) -> None:
    """Write ``text`` to ``target`` through a temporary file and a rename."""
    write_bytes_atomic(target, text.encode("utf-8"))


def remove_stale_temporaries(folder: Path) -> int:
    """Delete temporaries an interrupted run left behind; return how many."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    count = 0
    for entry in os.scandir(folder):
        if _TEMPORARY.match(entry.name) and entry.is_file(follow_symlinks=False):
            os.unlink(entry.path)
            count += 1
    return count


def refuse_outputs(outputs, inputs, overwrite: bool) -> None:
    """The one-line error for an output that would replace one of the command's inputs, that is not a regular
    file (a FIFO or a device: replacing /dev/null with a file is never meant), or that exists without
    ``overwrite``.

    Args:
        outputs: the paths the command will write.
        inputs: the files it reads (None entries are skipped).
        overwrite: --overwrite was given.
    """
    ins = [Path(i) for i in inputs if i is not None]
    for out in map(Path, outputs):
        for i in ins:
            if out.exists() and i.exists() and os.path.samefile(out, i) or out.resolve() == i.resolve():
                raise DatasetError(f"{out} is an input of this command ({i}); write the output somewhere else")
        if out.exists() and not stat.S_ISREG(os.stat(out).st_mode):
            raise DatasetError(f"{out} is not a regular file (a FIFO, a device or a folder); give a file path")
        refuse_existing(out, overwrite)


def refuse_existing(path, overwrite: bool) -> None:
    """The one-line error for an output that exists, unless ``overwrite``."""
    if not overwrite and os.path.exists(path):
        raise DatasetError(f"{path} exists; pass --overwrite to replace it")
