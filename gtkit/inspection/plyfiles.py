"""The 3-D scene as files any viewer opens: ``points.ply``, ``lines.ply``, ``plane.ply``
(open3d's writers, or gtkit's own binary PLY writer on a lean install)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GtkitError
from ..geometry import BendingPlane
from ..io import atomic_path
from .params import COLOUR_PLANE


class _LineBuilder:
    """Accumulates coloured line segments into one open3d LineSet."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.edges_l: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0

    def edges(self, verts: np.ndarray, edges: np.ndarray, colour: Sequence[float]) -> None:
        self.verts.append(np.asarray(verts, dtype=np.float64))
        self.edges_l.append(np.asarray(edges, dtype=np.int32) + self.n)
        self.cols.append(np.tile(np.asarray(colour, dtype=np.float64), (len(edges), 1)))
        self.n += len(verts)

    def polyline(self, verts: np.ndarray, colour: Sequence[float]) -> None:
        m = len(verts)
        if m >= 2:
            self.edges(verts, np.c_[np.arange(m - 1), np.arange(1, m)], colour)

    def build(self, o3d: Any) -> Any:
        ls = o3d.geometry.LineSet()
        if self.verts:
            ls.points = o3d.utility.Vector3dVector(np.vstack(self.verts))
            ls.lines = o3d.utility.Vector2iVector(np.vstack(self.edges_l))
            ls.colors = o3d.utility.Vector3dVector(np.vstack(self.cols))
        return ls


def _write_ply(path: Path, elements: list[tuple[str, np.ndarray]], comment: str) -> None:
    """Binary little-endian PLY of structured arrays, one per element (atomically); a face
    element is given as ``(count, packed bytes)`` and must come last."""
    names = {"f8": "double", "f4": "float", "u1": "uchar", "i4": "int"}
    head = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    body = b""
    for name, arr in elements:
        if arr.dtype.names is None:  # pre-packed bytes for list properties
            continue
        head.append(f"element {name} {len(arr)}")
        for prop in arr.dtype.names:
            head.append(f"property {names[arr.dtype[prop].str[1:]]} {prop}")
    for name, arr in elements:
        if arr.dtype.names is None:
            n_faces, packed = arr[0], arr[1]
            head += [f"element {name} {n_faces}", "property list uchar int vertex_indices"]
            body += packed
        else:
            body += arr.tobytes()
    head.append("end_header")
    with atomic_path(path) as tmp:
        tmp.write_bytes(("\n".join(head) + "\n").encode("ascii") + body)


def _write_plys_numpy(
    points_ply: Path,
    lines_ply: Path,
    plane_ply: Path,
    points: np.ndarray,
    colours: np.ndarray,
    mk_l: list[np.ndarray],
    fi_l: list[np.ndarray],
    sub_l: list[np.ndarray],
    lines: _LineBuilder,
    plane: BendingPlane | None,
) -> None:
    """The three PLY files with the same elements and properties as open3d's writer, for an
    install without open3d (``gtkit[3d]``)."""
    comment = "gtkit inspect (numpy writer)"
    rgb = [("red", "<u1"), ("green", "<u1"), ("blue", "<u1")]
    xyz = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    v = np.zeros(
        len(points),
        dtype=xyz + rgb + [(k, "<i4") for k in ("marker", "frame_index", "substituted")],
    )
    for i, k in enumerate("xyz"):
        v[k] = points[:, i]
    c = _to_u8(colours) if len(colours) else np.zeros((0, 3), np.uint8)
    for i, k in enumerate(("red", "green", "blue")):
        v[k] = c[:, i]
    for k, parts in (("marker", mk_l), ("frame_index", fi_l), ("substituted", sub_l)):
        v[k] = _col(parts).reshape(-1)
    _write_ply(points_ply, [("vertex", v)], comment)
    verts = np.vstack(lines.verts) if lines.verts else np.zeros((0, 3))
    edges = np.vstack(lines.edges_l) if lines.edges_l else np.zeros((0, 2), np.int32)
    ecol = _to_u8(np.vstack(lines.cols)) if lines.cols else np.zeros((0, 3), np.uint8)
    lv = np.zeros(len(verts), dtype=xyz)
    for i, k in enumerate("xyz"):
        lv[k] = verts[:, i]
    le = np.zeros(len(edges), dtype=[("vertex1", "<i4"), ("vertex2", "<i4"), *rgb])
    le["vertex1"], le["vertex2"] = edges[:, 0], edges[:, 1]
    for i, k in enumerate(("red", "green", "blue")):
        le[k] = ecol[:, i]
    _write_ply(lines_ply, [("vertex", lv), ("edge", le)], comment)
    if plane is not None:
        pv = np.zeros(4, dtype=xyz + rgb)
        for i, k in enumerate("xyz"):
            pv[k] = plane.corners[:, i]
        for i, k in enumerate(("red", "green", "blue")):
            pv[k] = _to_u8(np.asarray([COLOUR_PLANE]))[0, i]
        tris = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], dtype="<i4")
        faces = b"".join(b"\x03" + t.tobytes() for t in tris)
        _write_ply(
            plane_ply,
            [("vertex", pv), ("face", np.array([len(tris), faces], dtype=object))],
            comment,
        )


def _to_u8(colours: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.clip(np.round(colours * 255.0), 0, 255).astype(np.uint8))


def _col(parts: list[np.ndarray]) -> np.ndarray:
    if not parts:
        return np.zeros((0, 1), dtype=np.int32)
    return np.ascontiguousarray(np.concatenate(parts).astype(np.int32).reshape(-1, 1))


def _write_o3d(path: Path, writer: Any) -> None:
    """Write through an open3d writer atomically; open3d reports failure as False."""
    with atomic_path(path) as tmp:
        if not writer(tmp):
            raise GtkitError(f"{path}: open3d could not write the file")


def _plane_mesh(o3d: Any, plane: BendingPlane) -> Any:
    # Both windings, so viewers that cull back faces still show the quad from either side.
    tris = np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], dtype=np.int32)
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(plane.corners), o3d.utility.Vector3iVector(tris)
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.tile(COLOUR_PLANE, (4, 1)))
    return mesh
