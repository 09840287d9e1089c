"""The training table ``dataset.parquet`` (``docs/formats.md``): its columns and its one reader.

One row per paired camera frame: ``run, experiment, split, frame, t`` (s), ``dt_fbg`` (s),
the features ``dl_ch{c}_p{g}`` (nm, mode-corrected shifts) and the targets ``x_1..x_N,
y_1..y_N`` (mm, marker k relative to marker 1). Its key/value metadata holds the FBG processor,
the dataset config, the references, the summary and the reference noise as JSON
(:data:`META_KEYS`).

* :func:`feature_columns` / :func:`target_columns` — the ONE column ordering: features by
  (fibre, grating) number, targets by marker number, whatever the order in the file.
* :func:`read_dataset` — the Parquet file, checked, as a ``pyarrow.Table``.
* :func:`read_table` — the same as numpy arrays, :class:`TableData`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .markers import first_line

META_PROCESSOR = "gtkit.fbg_processor"
META_CONFIG = "gtkit.dataset_config"
META_REFERENCES = "gtkit.fbg_references"
META_SUMMARY = "gtkit.dataset_summary"
META_NOISE = "gtkit.fbg_reference_noise"
META_KEYS = (META_PROCESSOR, META_CONFIG, META_REFERENCES, META_SUMMARY, META_NOISE)

#: Columns every training table has besides its features and targets.
CORE_COLUMNS = ("run", "experiment", "split", "frame", "t")

FEATURE_RE = re.compile(r"^dl_ch(\d+)_p(\d+)$")
TARGET_RE = re.compile(r"^([xy])_(\d+)$")


def column_names(table_or_schema: Any) -> list[str]:
    """Column names of a ``pyarrow.Table`` / ``Schema``, a pandas frame or a list of names."""
    obj = table_or_schema
    if hasattr(obj, "schema") and hasattr(obj.schema, "names"):
        return list(obj.schema.names)
    if hasattr(obj, "names"):
        return list(obj.names)
    if hasattr(obj, "columns"):
        return [str(c) for c in obj.columns]
    if isinstance(obj, Sequence) and not isinstance(obj, str):
        return [str(c) for c in obj]
    raise TypeError(f"expected a pyarrow Table/Schema or column names, got {type(obj).__name__}")


def feature_columns(table_or_schema: Any) -> list[str]:
    """The feature columns ``dl_ch{c}_p{g}`` ordered by (fibre c, grating g) as numbers.

    This is the order the dataset builder writes them in, and the order every model's input
    has; a table whose columns were reordered still gives the same list.
    """
    names = column_names(table_or_schema)
    found = [(int(m[1]), int(m[2]), n) for n in names if (m := FEATURE_RE.match(n))]
    return [n for _, _, n in sorted(found)]


def feature_rows(features: Any, feature_names: list[str]) -> tuple[np.ndarray, bool]:
    """Check an estimator's input: ``(N, F)`` or ``(F,)`` nm in ``feature_names`` order ->
    ``((N, F) float64, single)``, ``single`` when one sample was given as ``(F,)``.

    Raises:
        InputError: any other shape, naming the expected one.
    """
    f = np.asarray(features, dtype=np.float64)
    single = f.ndim == 1
    if single:
        f = f[None, :]
    n = len(feature_names)
    if f.ndim != 2 or f.shape[1] != n:
        raise InputError(f"features must be (N, {n}) or ({n},) nm, got shape {np.shape(features)}")
    return f, single


def target_columns(table_or_schema: Any) -> list[str]:
    """The target columns ``x_1..x_N`` then ``y_1..y_N`` (mm), by marker number.

    ``table.select(target_columns(t))`` as an ``(R, 2N)`` array reshapes to ``(R, 2, N)``;
    ``.transpose(0, 2, 1)`` gives ``(R, N, 2)`` shapes.

    Raises:
        InputError: the x_k and y_k columns name different markers.
    """
    names = column_names(table_or_schema)
    found = sorted((int(m[2]), m[1], n) for n in names if (m := TARGET_RE.match(n)))
    xs = [(k, n) for k, c, n in found if c == "x"]
    ys = [(k, n) for k, c, n in found if c == "y"]
    if [k for k, _ in xs] != [k for k, _ in ys]:
        raise InputError("training table: x_k and y_k columns do not match")
    return [n for _, n in xs] + [n for _, n in ys]


def check_table(table: Any, source: str) -> None:
    """Raise an :class:`InputError` naming ``source`` unless ``table`` is a training table."""
    missing = [c for c in CORE_COLUMNS if c not in table.column_names]
    if missing:
        raise InputError(f"{source}: training table lacks column(s) {missing}")
    if not feature_columns(table):
        raise InputError(f"{source}: training table has no dl_ch*_p* feature columns")
    try:
        targs = target_columns(table)
    except InputError:
        targs = []
    n_x = len(targs) // 2
    if n_x == 0:
        raise InputError(f"{source}: training table needs matching x_k/y_k marker columns")
    expected = [f"x_{k}" for k in range(1, n_x + 1)] + [f"y_{k}" for k in range(1, n_x + 1)]
    if targs != expected:
        raise InputError(f"{source}: marker columns must be x_1..x_{n_x}, y_1..y_{n_x}")


def read_dataset(path: str | os.PathLike[str]) -> Any:
    """Read a training table as a ``pyarrow.Table``, checked (:func:`check_table`).

    Raises:
        InputError: naming the file: missing, not Parquet, not a training table.
    """
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: training table not found")
    try:
        table = pq.read_table(p)
    except Exception as exc:  # pyarrow raises several types for a corrupt file
        raise InputError(f"{p}: not a Parquet file ({first_line(exc)})") from None
    check_table(table, str(p))
    return table


def dataset_metadata(table: Any) -> dict[str, Any]:
    """The table's gtkit metadata, decoded: keys ``fbg_processor``, ``dataset_config``,
    ``fbg_references``, ``dataset_summary``, ``fbg_reference_noise`` (each absent if missing)."""
    meta = table.schema.metadata or {}
    out = {}
    for key in META_KEYS:
        raw = meta.get(key.encode())
        if raw is not None:
            out[key.split(".", 1)[1]] = json.loads(raw)
    return out


@dataclass
class TableData:
    """The numeric content of a training table, as numpy arrays.

    Attributes:
        features: ``(N, F)`` float64 nm, mode-corrected shifts, columns :func:`feature_columns`.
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
        raw = self.metadata.get(META_PROCESSOR)
        if raw is None:
            return None
        try:
            return json.loads(raw)
        except json.JSONDecodeError as exc:
            raise InputError(f"{self.source}: metadata {META_PROCESSOR} is not JSON") from exc


def read_table(table: Any) -> TableData:
    """A training table (``pyarrow.Table``, :class:`TableData` or a Parquet path) as arrays.

    Raises:
        InputError: naming the file: missing, not Parquet, not a training table, no rows.
    """
    import pyarrow as pa

    if isinstance(table, TableData):
        return table
    source = "<table>"
    if isinstance(table, (str, os.PathLike)):
        source = str(table)
        table = read_dataset(table)
    if not isinstance(table, pa.Table):
        raise InputError(f"{source}: expected a pyarrow.Table or a Parquet path")
    check_table(table, source)
    if table.num_rows == 0:
        raise InputError(f"{source}: training table is empty")
    feats = feature_columns(table)
    targs = target_columns(table)
    n_x = len(targs) // 2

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
