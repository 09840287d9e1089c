"""The training table as arrays: feature/target columns, :class:`TableData`, :func:`load_table`."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError

_FEATURE_RE = re.compile(r"^dl_ch(\d+)_p(\d+)$")
_TARGET_RE = re.compile(r"^([xy])_(\d+)$")


# --------------------------------------------------------------------------------------------
# the training table


def feature_columns(schema: Any) -> list[str]:
    """Names of the mode-corrected FBG feature columns ``dl_ch{c}_p{g}`` in (c, g) order.

    ``schema``: a ``pyarrow.Schema``/``Table`` or a list of column names.
    """
    names = _names(schema)
    found = [(int(m[1]), int(m[2]), n) for n in names if (m := _FEATURE_RE.match(n))]
    return [n for _, _, n in sorted(found)]


def target_columns(schema: Any) -> list[str]:
    """Names of the marker columns: ``x_1..x_N`` then ``y_1..y_N`` (marker order)."""
    names = _names(schema)
    found = [(m[1], int(m[2]), n) for n in names if (m := _TARGET_RE.match(n))]
    xs = [n for c, _, n in sorted(found) if c == "x"]
    ys = [n for c, _, n in sorted(found) if c == "y"]
    return xs + ys


def _names(schema: Any) -> list[str]:
    if hasattr(schema, "schema"):
        schema = schema.schema
    if hasattr(schema, "names"):
        return list(schema.names)
    return list(schema)


@dataclass
class TableData:
    """The numeric content of a training table, as numpy arrays.

    Attributes:
        features: ``(N, F)`` float64 nm, mode-corrected shifts.
        shapes: ``(N, M, 2)`` float64 mm, marker positions relative to marker 1.
        run, experiment, split, frame: ``(N,)`` str arrays.
        t: ``(N,)`` float64 s.
        feature_names: the F feature column names.
        metadata: the table's key/value metadata, decoded as str.
        source: where it came from (for error messages).
    """

    features: np.ndarray
    shapes: np.ndarray
    run: np.ndarray
    experiment: np.ndarray
    split: np.ndarray
    frame: np.ndarray
    t: np.ndarray
    feature_names: list[str]
    metadata: dict[str, str]
    source: str

    @property
    def n_markers(self) -> int:
        """Number of markers N of the table."""
        return int(self.shapes.shape[1])

    def subset(self, mask: np.ndarray) -> TableData:
        """Rows where the boolean ``mask`` (N,) is true."""
        return dataclasses.replace(
            self,
            features=self.features[mask],
            shapes=self.shapes[mask],
            run=self.run[mask],
            experiment=self.experiment[mask],
            split=self.split[mask],
            frame=self.frame[mask],
            t=self.t[mask],
        )

    def fbg_processor(self) -> dict[str, Any] | None:
        """The FbgProcessor dict stored under ``gtkit.fbg_processor``, or None."""
        raw = self.metadata.get("gtkit.fbg_processor")
        if raw is None:
            return None
        try:
            return json.loads(raw)
        except json.JSONDecodeError as exc:
            raise InputError(f"{self.source}: metadata gtkit.fbg_processor is not JSON") from exc


def load_table(table: Any) -> TableData:
    """Read a training table (``pyarrow.Table`` or path to Parquet) into :class:`TableData`.

    Raises :class:`InputError` naming the file when columns are missing or malformed.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if isinstance(table, TableData):
        return table
    source = "<table>"
    if isinstance(table, (str, os.PathLike)):
        source = str(table)
        try:
            table = pq.read_table(source)
        except FileNotFoundError as exc:
            raise InputError(f"{source}: training table not found") from exc
        except (OSError, pa.ArrowInvalid) as exc:
            raise InputError(f"{source}: not a readable Parquet file ({exc})") from exc
    if not isinstance(table, pa.Table):
        raise InputError(f"{source}: expected a pyarrow.Table or a Parquet path")
    feats = feature_columns(table)
    targs = target_columns(table)
    missing = [
        c for c in ("run", "experiment", "split", "frame", "t") if c not in table.column_names
    ]
    if missing:
        raise InputError(f"{source}: training table lacks column(s) {missing}")
    if not feats:
        raise InputError(f"{source}: training table has no dl_ch*_p* feature columns")
    n_x = sum(1 for c in targs if c.startswith("x_"))
    if n_x == 0 or len(targs) != 2 * n_x:
        raise InputError(f"{source}: training table needs matching x_k/y_k marker columns")
    expected = [f"x_{k}" for k in range(1, n_x + 1)] + [f"y_{k}" for k in range(1, n_x + 1)]
    if targs != expected:
        raise InputError(f"{source}: marker columns must be x_1..x_{n_x}, y_1..y_{n_x}")
    if table.num_rows == 0:
        raise InputError(f"{source}: training table is empty")

    def num(cols: list[str]) -> np.ndarray:
        return np.column_stack(
            [table.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in cols]
        )

    def text(col: str) -> np.ndarray:
        return np.asarray(table.column(col).to_pylist(), dtype=object).astype(str)

    xy = num(targs)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    return TableData(
        features=num(feats),
        shapes=np.stack([xy[:, :n_x], xy[:, n_x:]], axis=-1),
        run=text("run"),
        experiment=text("experiment"),
        split=text("split"),
        frame=text("frame"),
        t=table.column("t").to_numpy(zero_copy_only=False).astype(np.float64),
        feature_names=feats,
        metadata=meta,
        source=source,
    )
