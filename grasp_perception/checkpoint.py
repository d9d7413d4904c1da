"""Safe loading of torch checkpoint files (no code execution), with clear errors."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def load_torch_file(path: str | os.PathLike, *, what: str,
                    error: type[Exception] = ValueError) -> Any:
    """
    Load ``path`` with ``torch.load(..., weights_only=True)`` onto the CPU.

    Parameters
    ----------
    path
        The checkpoint file.
    what
        How the file is named in error messages (e.g. ``'SAM checkpoint'``).
    error
        Exception type raised for a missing or unreadable file.

    Raises
    ------
    error
        The file does not exist, or is corrupt or not a torch checkpoint.

    """
    import torch
    p = Path(path)
    if not p.is_file():
        raise error(f'{what} {p} does not exist')
    try:
        return torch.load(p, map_location='cpu', weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise error(f'{what} {p} is corrupt or not a torch checkpoint: '
                    f'{type(exc).__name__}: {exc}') from exc
