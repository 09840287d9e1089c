"""What the extraction reads besides the images' pixels: the stereo pairs of a frames folder
(matched by name) and the calibration file (given, or found beside the recording)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import StereoCalib, load_stereo
from ..errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

#: ``(frame name, left image path or None, right image path or None)``.
Pair = tuple[str, str | None, str | None]


def _natural_key(name: str) -> tuple[Any, ...]:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _list_side(folder: Path) -> dict[str, str]:
    # Plain strings from scandir, not Path objects: a 100 k-frame listing stays a few MiB
    # (Path objects cost ~1.7 KiB per frame pair).
    out: dict[str, str] = {}
    with os.scandir(folder) as it:
        for e in it:
            stem, ext = os.path.splitext(e.name)
            # A name that is not UTF-8 (lone surrogates) cannot go into Parquet: the frame id
            # shows its bytes as \xNN escapes; the path keeps the real name for reading.
            stem = os.fsencode(stem).decode("utf-8", "backslashreplace")
            if ext.lower() in IMAGE_SUFFIXES and not e.name.startswith(".") and e.is_file():
                if stem in out:
                    raise InputError(
                        f"{folder}: frame {stem!r} exists twice "
                        f"({os.path.basename(out[stem])}, {e.name})"
                    )
                out[stem] = os.path.join(folder, e.name)
    return out


def list_pairs(frames_dir: str | os.PathLike[str]) -> list[Pair]:
    """``(frame, left path or None, right path or None)`` for every frame in ``left/`` or
    ``right/`` (PNG/JPEG), in natural order of the frame names; paths are strings.

    Raises:
        InputError: the folder or its ``left/`` / ``right/`` is missing, or holds no frames.
    """
    root = Path(frames_dir)
    if not root.is_dir():
        raise InputError(f"{root}: frames folder not found")
    sides = []
    for name in ("left", "right"):
        d = root / name
        if not d.is_dir():
            raise InputError(
                f"{root}: no {name}/ folder (expected left/ and right/ with identical file names)"
            )
        sides.append(_list_side(d))
    names = sorted(set(sides[0]) | set(sides[1]), key=_natural_key)
    if not names:
        raise InputError(f"{root}: no frames (PNG or JPEG) in left/ or right/")
    return [(n, sides[0].get(n), sides[1].get(n)) for n in names]


def _calib_dict(calib: StereoCalib) -> dict[str, Any]:
    w, h = calib.image_size
    return {
        "K1": np.ascontiguousarray(calib.K1, dtype=np.float64),
        "D1": np.ascontiguousarray(calib.D1, dtype=np.float64),
        "K2": np.ascontiguousarray(calib.K2, dtype=np.float64),
        "D2": np.ascontiguousarray(calib.D2, dtype=np.float64),
        "R": np.ascontiguousarray(calib.R, dtype=np.float64),
        "T": np.ascontiguousarray(calib.T, dtype=np.float64),
        "image_width": int(w),
        "image_height": int(h),
    }


def calibration_candidates(frames_dir: str | os.PathLike[str]) -> list[Path]:
    """Where :func:`find_calibration` looks for ``stereo.yaml``, in order (duplicates removed).

    1. ``./stereo.yaml``: where ``gtkit calibrate`` writes by default;
    2. ``FRAMES/../stereo.yaml``: beside the run (``REC/<run>/stereo.yaml``);
    3. ``FRAMES/../../stereo.yaml``: the recording folder (``gtkit calibrate calib/`` run there);
    4. ``FRAMES/../../calib/stereo.yaml``: the recording's ``calib/`` folder;
    5. ``FRAMES/../../results/calib/stereo.yaml``: ``gtkit run . --out results`` run in it;
    6. ``./results/calib/stereo.yaml``: ``gtkit run REC`` (default ``--out results``) run here.

    Paths are spelled from the current directory and ``frames_dir`` as given (``..`` folded,
    symlinks not resolved), so an error message reads like the command line. A simulator's
    ``truth/stereo.yaml`` is never used: it is the answer, not a measurement.
    """
    frames = os.fspath(frames_dir)
    spelled = [
        os.path.join(".", "stereo.yaml"),
        os.path.join(frames, "..", "stereo.yaml"),
        os.path.join(frames, "..", "..", "stereo.yaml"),
        os.path.join(frames, "..", "..", "calib", "stereo.yaml"),
        os.path.join(frames, "..", "..", "results", "calib", "stereo.yaml"),
        os.path.join(".", "results", "calib", "stereo.yaml"),
    ]
    out: list[Path] = []
    seen: set[str] = set()
    for c in spelled:
        key = os.path.abspath(c)
        if key in seen:
            continue
        seen.add(key)
        out.append(Path(os.path.normpath(c)))
    return out


def _spell(path: Path) -> str:
    s = str(path)
    return s if os.path.isabs(s) or s.startswith("..") else os.path.join(".", s)


def find_calibration(frames_dir: str | os.PathLike[str]) -> Path:
    """The ``stereo.yaml`` for ``frames_dir`` when none is given: the first of
    :func:`calibration_candidates` that exists.

    Raises:
        InputError: none exists; the one-line message lists every place looked at.
    """
    cands = calibration_candidates(frames_dir)
    for c in cands:
        if c.is_file():
            return c
    looked = ", ".join(_spell(c) for c in cands)
    raise InputError(
        f"{frames_dir}: no calibration given and no stereo.yaml found (looked at, in order: "
        f"{looked}); run `gtkit calibrate DIR --square MM` or pass --calib FILE"
    )


def _resolve_calib(
    calib: StereoCalib | str | os.PathLike[str] | None, frames_dir: str | os.PathLike[str] = "."
) -> tuple[StereoCalib, str]:
    if calib is None:
        calib = find_calibration(frames_dir)
    if isinstance(calib, StereoCalib):
        return calib, "<StereoCalib>"
    return load_stereo(calib), str(calib)


def _check_sizes(pairs: list[Pair], calib: StereoCalib, calib_name: str) -> None:
    """The first readable pair must match the calibration's image size (a whole recording at
    the wrong size is an input error, not thousands of rejections)."""
    from .. import _gtkit

    for _, lp, rp in pairs:
        if lp is None or rp is None:
            continue
        try:
            sizes = [(p, _gtkit.image_size(str(p))) for p in (lp, rp)]
        except (OSError, ValueError):
            continue
        for p, (w, h) in sizes:
            if (w, h) != tuple(calib.image_size):
                cw, ch = calib.image_size
                raise InputError(
                    f"{p}: image is {w}x{h} px but the calibration {calib_name} is for {cw}x{ch} px"
                )
        return


def _complete(pairs: list[Pair]) -> list[tuple[str, str, str]]:
    return [(n, lp, rp) for n, lp, rp in pairs if lp is not None and rp is not None]


def _sample(pairs: list[Pair], k: int) -> list[tuple[str, str, str]]:
    full = _complete(pairs)
    if not full:
        return []
    k = max(1, min(k, len(full)))
    # Evenly spread (deterministic) so the sample sees the tip move.
    idx = sorted({round(i * (len(full) - 1) / max(k - 1, 1)) for i in range(k)})
    return [full[i] for i in idx]
