"""What a malicious checkpoint holds: an object whose unpickling runs a command (it creates a
marker file, so a test sees whether loading ran it). Shared by the load-safety tests."""

from __future__ import annotations

import os
from pathlib import Path


class RunsCode:
    """Pickles as ``os.system("touch MARKER")``: unpickling it creates ``marker``."""

    def __init__(self, marker: str | os.PathLike) -> None:
        self.marker = Path(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))
