"""Output of the benchmarks: markdown tables for the terminal and JSON files for the record."""

from __future__ import annotations

import json
import os
import resource
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]], numeric=None) -> str:
    """A markdown table; columns in `numeric` (indices; default all but the first) right-aligned."""
    numeric = set(range(1, len(header))) if numeric is None else set(numeric)
    align = ["---:" if i in numeric else "---" for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_json(path: str | os.PathLike, result: Any) -> Path:
    """`result` as indented JSON at `path`, written to a temp file and renamed (never half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=2, default=str))
    tmp.replace(path)
    return path


def machine_info(**extra: Any) -> dict[str, Any]:
    """Threads, CPUs, load average and peak memory of this process (the context of a figure)."""
    return {
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **extra,
    }
