"""OpenIGTLink output for ``gtkit live``: the estimated shape in 3D Slicer (SlicerIGT's
OpenIGTLinkIF) or any other OpenIGTLink peer, over ``pyigtl`` (``gtkit[igtl]``).

Per estimate :class:`IgtlSink` sends three messages, all stamped with the sample's time:

============================  ===========  =====================================================
device name                   type         content
============================  ===========  =====================================================
``<prefix>Shape``             POLYDATA     the M (30) markers as points ``(x, y, 0)`` mm and one
                                           polyline cell through them, base to tip (a model
                                           node in Slicer). With ``shape="point"`` a POINT
                                           message instead (a markups point list), one point
                                           per marker named ``M1..M30``.
``<prefix>Tip``               TRANSFORM    4x4, mm: translation = the tip; x axis = the tip
                                           tangent (marker M-1 to M), z = the bending-plane
                                           normal, y = z x x (a linear transform node; put a
                                           needle model under it)
``<prefix>Status``            STRING       JSON ``{"seq", "t", "sigma_max_mm", "warning",
                                           "sigma_mm": [[sx, sy] x M]}``
============================  ===========  =====================================================

Frame: the model's own frame, the paper's ground-truth frame: origin at marker 1 (the CDM
base), axes those of the left camera projected into the bending plane, so z = 0 for every
point. Slicer shows it in RAS mm as is; to place it beside a patient model, put the three nodes
under one linear transform (the base's registration to the patient, e.g. from SlicerIGT's
fiducial registration). ``docs/live.md`` walks through the Slicer side.

The sink either **serves** (default: Slicer connects as an OpenIGTLink *client* to
``HOST:PORT``) or **connects** to a peer that serves (Slicer's connector set to *server*).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..extras import require

DEFAULT_PORT = 18944  # the IANA-registered OpenIGTLink port
SHAPE_KINDS = ("polydata", "point")


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``HOST`` or ``:PORT`` -> (host, port); default port 18944.

    Raises:
        ConfigError: the port is not an integer in 1..65535 (0 is allowed: a free port).
    """
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_PORT)
    host = host or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--igtl {text!r}: expected HOST:PORT with a numeric port")
    return host, int(port)


def tip_transform(shape_mm: np.ndarray) -> np.ndarray:
    """4x4 transform of the tip, mm: origin at the last marker, x along the tip tangent.

    Args:
        shape_mm: ``(M, 2)`` marker positions, mm (M >= 2; with M = 1, the TPE model, the
            rotation is the identity).
    """
    s = np.asarray(shape_mm, dtype=np.float64)
    m = np.eye(4)
    m[:2, 3] = s[-1]
    if len(s) >= 2:
        d = s[-1] - s[-2]
        n = float(np.hypot(*d))
        if n > 0:
            c, si = d / n
            # rotation about z by the tangent's angle: x -> tangent, z stays the plane normal
            m[:2, :2] = [[c, -si], [si, c]]
    return m


@dataclass
class IgtlStats:
    """What the sink did: estimates handed to it and messages queued for the peer."""

    estimates: int = 0
    messages: int = 0
    connected_at_first_send: bool = False


class IgtlSink:
    """Send each live estimate over OpenIGTLink; use as ``run_live(..., on_result=sink)``.

    Args:
        address: ``HOST:PORT``. Serving, HOST ``127.0.0.1``/``localhost`` binds the loopback;
            any other HOST is taken as a network interface name (``eth0``), which is how pyigtl
            picks the address to bind. Connecting, HOST is the peer.
        mode: ``"server"`` (Slicer connects to us) or ``"client"`` (we connect to Slicer).
        shape: ``"polydata"`` (a model) or ``"point"`` (a point list).
        prefix: device-name prefix (default ``gtkit``).
    """

    def __init__(
        self,
        address: str,
        *,
        mode: str = "server",
        shape: str = "polydata",
        prefix: str = "gtkit",
    ) -> None:
        if mode not in ("server", "client"):
            raise ConfigError(f"OpenIGTLink mode must be server or client, got {mode!r}")
        if shape not in SHAPE_KINDS:
            raise ConfigError(f"OpenIGTLink shape must be one of {SHAPE_KINDS}, got {shape!r}")
        self._igtl = require("pyigtl", "gtkit live --igtl")
        self.host, self.port = parse_address(address)
        self.mode, self.shape, self.prefix = mode, shape, prefix
        self.stats = IgtlStats()
        if mode == "server":
            local = self.host in ("127.0.0.1", "localhost")
            kwargs = {} if local else {"iface": self.host}
            try:
                self.peer = self._igtl.OpenIGTLinkServer(
                    port=self.port, local_server=local, **kwargs
                )
            except OSError as exc:
                raise ConfigError(
                    f"OpenIGTLink server on {self.host}:{self.port}: {exc.strerror or exc}"
                ) from None
            self.port = int(self.peer.server_address[1])
        else:
            self.peer = self._igtl.OpenIGTLinkClient(host=self.host, port=self.port)
        self._polyline: np.ndarray | None = None

    def messages(self, rec: dict[str, Any]) -> list[Any]:
        """The OpenIGTLink messages of one live record (``shape_mm`` (M, 2) mm, ...)."""
        igtl = self._igtl
        shape = np.asarray(rec["shape_mm"], dtype=np.float64)
        m = len(shape)
        pts = np.c_[shape, np.zeros(m)]
        ts = float(rec["t"])
        if self.shape == "polydata":
            if self._polyline is None or len(self._polyline) != m + 1:
                self._polyline = np.r_[m, np.arange(m)].astype(np.uint32)
            geo = igtl.PolyDataMessage(
                points=pts.astype(np.float32),
                lines=self._polyline,
                device_name=f"{self.prefix}Shape",
                timestamp=ts,
            )
        else:
            colour = [255, 60, 60, 255] if rec.get("warning") else [60, 200, 60, 255]
            geo = igtl.PointMessage(
                positions=pts,
                names=[f"M{k + 1}" for k in range(m)],
                rgba_colors=colour,
                diameters=[0.8] * m,
                groups="gtkit",
                device_name=f"{self.prefix}Shape",
                timestamp=ts,
            )
        tip = igtl.TransformMessage(
            matrix=tip_transform(shape), device_name=f"{self.prefix}Tip", timestamp=ts
        )
        status = igtl.StringMessage(
            json.dumps(
                {
                    "seq": rec.get("seq"),
                    "t": ts,
                    "sigma_max_mm": rec.get("sigma_max_mm"),
                    "warning": bool(rec.get("warning")),
                    "sigma_mm": rec.get("sigma_mm"),
                },
                separators=(",", ":"),
            ),
            device_name=f"{self.prefix}Status",
            timestamp=ts,
        )
        return [geo, tip, status]

    def __call__(self, rec: dict[str, Any]) -> None:
        if self.stats.estimates == 0:
            self.stats.connected_at_first_send = bool(self.peer.is_connected())
        for msg in self.messages(rec):
            self.peer.send_message(msg, wait=False)
            self.stats.messages += 1
        self.stats.estimates += 1

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until a peer is connected (or ``timeout_s`` passes); True if connected."""
        deadline = time.time() + timeout_s
        while not self.peer.is_connected():
            if time.time() > deadline:
                return False
            time.sleep(0.01)
        return True

    def drain(self, timeout_s: float = 2.0) -> None:
        """Wait until the queued messages have gone out (or ``timeout_s`` passes)."""
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            with self.peer.lock_outgoing_messages:
                if not self.peer.outgoing_messages:
                    return
            if not self.peer.is_connected():
                return
            time.sleep(0.005)

    def close(self) -> None:
        self.drain()
        self.peer.stop()
