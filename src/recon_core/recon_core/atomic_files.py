"""Files written whole or not at all: written to a partial file beside the target, then renamed
onto it.

A kill or an error mid-write then leaves the old file or none, never a truncated one that a
resumed job or a user would take for complete. Resumable jobs (dataset generation, training,
planner evaluation) treat a file's presence as "this step is done", so this matters there.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def partial_path(path: Path) -> Path:
    """Where ``path`` is written first: x.npz -> x.partial.npz. The suffix stays last, so
    numpy, zipfile and torch write the name as given."""
    path = Path(path)
    return path.with_name(f"{path.stem}.partial{path.suffix}")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """The partial path to write ``path``'s content to; on leaving the block it replaces
    ``path``, or, when the block raised, it is removed and ``path`` is left as it was."""
    path = Path(path)
    partial = partial_path(path)
    try:
        yield partial
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    partial.replace(path)


def write_text_atomically(path: Path, text: str) -> None:
    with atomic_path(path) as partial:
        partial.write_text(text, encoding="utf-8")


def write_json_atomically(path: Path, data, **dumps) -> None:
    """``data`` as JSON (indent 1 unless ``dumps`` says otherwise), written whole."""
    write_text_atomically(path, json.dumps(data, **({"indent": 1} | dumps)))
