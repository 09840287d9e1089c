"""Parameters and shared constants of ``gtkit inspect``: drawing parameters, colours,
and whether open3d and a display are available."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

from ..config import from_file, from_mapping, section_of
from ..errors import ConfigError, GtkitError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# RGB in [0, 1]; one colour per meaning, shared by the PLY files, the PNG and the window.
COLOUR_SUBSTITUTED = (0.85, 0.0, 0.85)
COLOUR_GHOST = (0.62, 0.62, 0.62)
COLOUR_LEFT_CAMERA = (0.12, 0.40, 0.80)
COLOUR_RIGHT_CAMERA = (0.95, 0.50, 0.05)
COLOUR_PLANE = (0.20, 0.70, 0.35)
COLOUR_OUTLIER = (0.90, 0.10, 0.10)


# --------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class InspectParams:
    """Drawing parameters of ``gtkit inspect`` (TOML: top-level keys or an ``[inspect]`` table).

    Attributes:
        frustum_depth_mm: depth of each camera frustum drawn, mm (default 30).
        max_frames: most frames drawn in the 3-D view; a larger selection is thinned evenly
            (first and last kept) and the summary says so (default 200).
        plane_margin_mm: margin of the bending-plane quad around the shown markers, mm (3).
        plane_min_aspect: smallest ratio of the second to the first singular value for which
            the markers span a plane; below it (a straight CDM) no plane is fitted (0.01).
        dpi: resolution of the PNGs, dots per inch (default 130).
        png_renderer: ``"matplotlib"`` (default: legend, axes in mm, byte-stable, needs no GPU)
            or ``"open3d"`` (Filament offscreen renderer; needs a Vulkan driver when headless).
        open3d_timeout_s: the open3d renderer runs in a child process, killed after this many
            seconds, s (default 60): Filament on a software Vulkan driver can hang.
        roi_margin_px: margin of the zoomed overlay panels around the markers, px (40).
        epipolar_samples: points per epipolar curve; the curve is bent by lens distortion
            (default 120).
        label_fontsize: font size of the order numbers in the overlay, pt (6).
    """

    frustum_depth_mm: float = 30.0
    max_frames: int = 200
    plane_margin_mm: float = 3.0
    plane_min_aspect: float = 0.01
    dpi: int = 130
    png_renderer: str = "matplotlib"
    open3d_timeout_s: float = 60.0
    roi_margin_px: float = 40.0
    epipolar_samples: int = 120
    label_fontsize: float = 6.0

    def __post_init__(self) -> None:
        if self.png_renderer not in ("matplotlib", "open3d"):
            raise ConfigError(
                f"png_renderer must be 'matplotlib' or 'open3d', got {self.png_renderer!r}"
            )
        for name in (
            "frustum_depth_mm",
            "max_frames",
            "dpi",
            "epipolar_samples",
            "open3d_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.epipolar_samples < 2:
            raise ConfigError(f"epipolar_samples must be >= 2, got {self.epipolar_samples}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: str = "config") -> InspectParams:
        """Defaults overridden by ``values`` (top-level keys or an ``inspect`` table); unknown
        keys, wrong types (``dpi = 130.9`` is refused, not truncated) and out-of-range values
        raise :class:`ConfigError` naming ``source`` and the key."""
        mapping, where = section_of(dict(values), "inspect", source)
        return from_mapping(cls, mapping, where)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> InspectParams:
        """Read parameters from a TOML file (top level or ``[inspect]``)."""
        return from_file(cls, path, "inspect")


# --------------------------------------------------------------------------------------------
# open3d availability


def require_open3d() -> Any:
    """Import and return open3d, or raise a one-line :class:`GtkitError` saying what is missing.

    open3d's wheel links ``libusb-1.0.so.0`` (and ``libgomp``) at import; on a bare Debian/Ubuntu
    the import fails with an ``OSError`` naming that library, which is turned into a message
    with the package to install.
    """
    try:
        import open3d
    except ModuleNotFoundError as exc:
        if exc.name != "open3d":
            raise
        from ..extras import MissingExtraError, missing_extra_message

        raise MissingExtraError(
            missing_extra_message("open3d", "open3d's PLY writer and window")
        ) from None
    except ImportError as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        lib = re.search(r"(lib[\w.+-]+\.so[\w.]*)", msg)
        if lib:
            hint = {
                "libusb": "apt-get install libusb-1.0-0",
                "libgomp": "apt-get install libgomp1",
            }
            pkg = next((v for k, v in hint.items() if lib.group(1).startswith(k)), None)
            fix = f"; install it ({pkg})" if pkg else "; install that system library"
            raise GtkitError(
                f"open3d cannot be imported: missing system library {lib.group(1)}{fix}"
            ) from None
        raise GtkitError(
            f"open3d cannot be imported ({msg}); install it with `pip install 'gtkit[3d]'`"
        ) from None
    except OSError as exc:  # a broken shared object rather than a missing module
        raise GtkitError(f"open3d cannot be imported: {str(exc).splitlines()[0]}") from None
    return open3d


def display_available() -> bool:
    """True when ``$DISPLAY`` or ``$WAYLAND_DISPLAY`` names a display a window could open on."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
