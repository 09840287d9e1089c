"""One shared rig clock for the 15 Hz cameras and the 100 Hz FBG interrogator.

Each stream has a nominal period, a per-sample jitter of its true sample time (the camera is
software-triggered: exposure mid-times wander by about a millisecond; the interrogator runs on
its own crystal), and a logging latency: the timestamp written to the files is the true time
plus a mean latency plus a small per-sample jitter. The difference of the two mean latencies is
the "small latency offset" a pairing sees as a bias of ``t_fbg - t_camera``. The interrogator
occasionally drops a sample (a lost packet).

:func:`expected_mean_abs_dt` states what mean ``|t_fbg - t_camera|`` nearest-timestamp pairing
must find under this model (100 Hz alone gives 2.5 ms; jitter and drops add to it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class TimingParams:
    """Timing model of both streams (tags as in ``shared/rig-model.md``).

    Attributes:
        camera_rate_hz: stereo frame rate [P] (15).
        camera_jitter_s: sigma of each exposure mid-time about its nominal slot, s [E].
        camera_latency_s: mean of logged minus true camera time, s [E].
        camera_latency_jitter_s: sigma of that latency, s [E].
        fbg_rate_hz: interrogator rate [P] (100).
        fbg_jitter_s: sigma of each FBG sample time about its slot, s [E].
        fbg_latency_s: mean of logged minus true FBG time, s [E].
        fbg_latency_jitter_s: sigma of that latency, s [E].
        fbg_drop_prob: probability that one FBG sample is lost [E].
        camera_phase_max_s: the camera's first slot starts uniformly in [0, this) after the
            FBG's, s.
    """

    camera_rate_hz: float = 15.0
    camera_jitter_s: float = 0.0015
    camera_latency_s: float = 0.004
    camera_latency_jitter_s: float = 0.0005
    fbg_rate_hz: float = 100.0
    fbg_jitter_s: float = 0.0001
    fbg_latency_s: float = 0.001
    fbg_latency_jitter_s: float = 0.0002
    fbg_drop_prob: float = 0.002
    camera_phase_max_s: float = 0.05

    def __post_init__(self) -> None:
        if self.camera_rate_hz <= 0 or self.fbg_rate_hz <= 0:
            raise ConfigError("timing: rates must be > 0")
        for name in (
            "camera_jitter_s",
            "fbg_jitter_s",
            "camera_latency_jitter_s",
            "fbg_latency_jitter_s",
        ):
            period = 1.0 / (self.camera_rate_hz if name.startswith("camera") else self.fbg_rate_hz)
            if not 0 <= getattr(self, name) < period / 8:
                raise ConfigError(f"timing.{name} must be in [0, period/8) so samples stay ordered")
        if not 0 <= self.fbg_drop_prob < 0.5:
            raise ConfigError("timing.fbg_drop_prob must be in [0, 0.5)")

    @property
    def latency_offset_s(self) -> float:
        """Mean bias of logged ``t_fbg - t_camera`` for simultaneous true times, s."""
        return self.fbg_latency_s - self.camera_latency_s


def _stream(
    t0: float,
    t1: float,
    rate: float,
    jitter: float,
    latency: float,
    lat_jitter: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    n = max(int(np.floor((t1 - t0) * rate)) + 1, 0)
    slots = t0 + np.arange(n) / rate
    t_true = slots + jitter * rng.standard_normal(n)
    t_log = t_true + latency + lat_jitter * rng.standard_normal(n)
    # Jitters below period/8 cannot reorder slots; the sort only guards float ties.
    return t_true, np.maximum.accumulate(t_log)


def camera_times(
    t0: float, t1: float, rng: np.random.Generator, params: TimingParams = TimingParams()
) -> tuple[np.ndarray, np.ndarray]:
    """Camera frames in ``[t0, t1]`` s: ``(t_true (N,) exposure mid-time s, t (N,) logged s)``."""
    phase = rng.uniform(0.0, params.camera_phase_max_s)
    return _stream(
        t0 + phase,
        t1,
        params.camera_rate_hz,
        params.camera_jitter_s,
        params.camera_latency_s,
        params.camera_latency_jitter_s,
        rng,
    )


def fbg_times(
    t0: float, t1: float, rng: np.random.Generator, params: TimingParams = TimingParams()
) -> tuple[np.ndarray, np.ndarray]:
    """FBG samples in ``[t0, t1]`` s after drops: ``(t_true (M,) s, t (M,) logged s)``."""
    t_true, t_log = _stream(
        t0,
        t1,
        params.fbg_rate_hz,
        params.fbg_jitter_s,
        params.fbg_latency_s,
        params.fbg_latency_jitter_s,
        rng,
    )
    keep = rng.random(t_true.size) >= params.fbg_drop_prob
    return t_true[keep], t_log[keep]


def nearest_dt(t_camera: np.ndarray, t_fbg: np.ndarray) -> np.ndarray:
    """``t_fbg - t_camera`` of the nearest FBG sample for each camera time, ``(N,)`` s.

    Both arrays sorted, logged times.
    """
    t_camera = np.asarray(t_camera, dtype=np.float64)
    t_fbg = np.asarray(t_fbg, dtype=np.float64)
    j = np.clip(np.searchsorted(t_fbg, t_camera), 1, t_fbg.size - 1)
    before, after = t_fbg[j - 1], t_fbg[j]
    pick = np.where(np.abs(after - t_camera) < np.abs(t_camera - before), after, before)
    return pick - t_camera


def expected_mean_abs_dt(
    params: TimingParams = TimingParams(), *, duration_s: float = 4000.0, seed: int = 12345
) -> float:
    """Mean ``|t_fbg - t_camera|`` (s) that nearest-timestamp pairing yields under the model.

    Evaluated by Monte Carlo over ``duration_s`` of simulated streams (60 k frames by default:
    standard error about 0.01 ms), with a fixed seed so the value is reproducible.
    """
    rng = np.random.default_rng(seed)
    _, tc = camera_times(1.0, duration_s, rng, params)
    _, tf = fbg_times(0.0, duration_s + 1.0, rng, params)
    return float(np.mean(np.abs(nearest_dt(tc, tf))))
