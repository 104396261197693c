"""Output files written under a temporary name (``NAME.partial``) and renamed: a reader, or a run that
fails half-way, never sees a file that looks complete (the rename is atomic on one file system)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable


def write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp)`` the content to ``path``'s temporary name, then rename it to ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    write(tmp)
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    write_atomic(path, lambda tmp: tmp.write_text(text))
