"""A run's CSV logs (log.csv, curve.csv): a row per call, flushed, kept up to a resume's step."""

import csv
import math
import pathlib
from typing import Any, Mapping, Optional

import numpy as np


class CsvLog:
    """CSV log flushed per row. With `keep_until_env_steps` (a resume), the rows of an
    existing file up to that env step are kept and later ones dropped; else a fresh file."""

    def __init__(self, path: pathlib.Path, columns, keep_until_env_steps: Optional[int] = None):
        self.path, self.columns = path, list(columns)
        rows = []
        if path.exists() and keep_until_env_steps is not None:
            with path.open(newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["env_steps"])) <= keep_until_env_steps]
        self.file = path.open("w", newline="")
        self.writer = csv.DictWriter(self.file, self.columns, extrasaction="ignore")
        self.writer.writeheader()
        self.writer.writerows(rows)
        self.file.flush()

    def write(self, row: Mapping[str, Any]) -> None:
        """One row; a non-finite number (a mean over no finished episode) is left empty."""
        self.writer.writerow(
            {k: "" if isinstance(v, (float, np.floating)) and not math.isfinite(v) else v for k, v in row.items()}
        )
        self.file.flush()

    def close(self) -> None:
        self.file.close()
