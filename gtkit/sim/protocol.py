"""The experiment protocol: which runs a recording holds and how the cable moves in each.

Experiments are free space plus six obstacle placements (base / centre / tip, left / right).
Every bend drives the cable from 0 to ``cable_max_mm`` and back at a constant speed in
0.1-0.4 mm/s [P], with rest periods at zero cable before and after (the reference state)
and a short hold at the peak. Free-space runs bend left and right; a placement's runs bend
toward the obstacle's side, so contact happens during the bend.

Presets:

* ``paper``: 59 training bends (about 62 k camera samples at 15 Hz) and separate test runs
  (about 38 k); the two out-of-distribution placements (default ``base_left`` and
  ``centre_left``) appear only in test runs.
* ``sample``: small enough to ship with its rendered frames (well under 20 MB), big enough to
  train a meaningful model: every experiment, train and test runs, fast bends, plus one short
  camera clip with hard cases (glare, a hidden marker, a red distractor, noise) for rendering.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..formats.vocab import EXPERIMENTS, PAPER_OOD

PRESETS = ("sample", "paper")
HARD_CASES = ("glare", "hidden", "distractor", "noise")


@dataclass(frozen=True)
class Bend:
    """One bend: rest, load at ``speed``, hold, unload, rest. Times in s, cable in mm."""

    t_start: float
    t_peak: float
    t_end: float
    cable_max_mm: float
    speed_mm_s: float
    direction: str
    hold_s: float

    def to_json(self) -> dict:
        """The run.json entry."""
        return {
            "t_start": round(self.t_start, 6),
            "t_peak": round(self.t_peak, 6),
            "t_end": round(self.t_end, 6),
            "cable_max_mm": self.cable_max_mm,
            "speed_mm_s": round(self.speed_mm_s, 6),
            "direction": self.direction,
        }


@dataclass(frozen=True)
class RunSpec:
    """One run (recording session).

    Attributes:
        name: folder name, e.g. ``centre_left_03``.
        experiment: one of :data:`EXPERIMENTS`.
        split: ``train`` or ``test`` (the protocol's suggestion).
        ood: the placement is held out of training.
        tendon: ``left`` or ``right``.
        bends: the bends in time order.
        duration_s: run length, s (FBG logs all of it).
        camera_window: ``(t0, t1)`` s during which the cameras record.
        render_designated: the run is one whose frames ``--render N`` renders.
        hard_cases: ``(first_frame, n_frames, case)`` spans of hard cases for rendering.
    """

    name: str
    experiment: str
    split: str
    ood: bool
    tendon: str
    bends: tuple[Bend, ...]
    duration_s: float
    camera_window: tuple[float, float]
    render_designated: bool = False
    hard_cases: tuple[tuple[int, int, str], ...] = field(default=())

    def cable_at(self, t: np.ndarray) -> np.ndarray:
        """Motor cable displacement at times ``t`` ``(M,)`` s: ``(M,)`` mm (piecewise linear)."""
        knots_t, knots_u = [0.0], [0.0]
        for b in self.bends:
            t_up = b.cable_max_mm / b.speed_mm_s
            knots_t += [b.t_start, b.t_start + t_up, b.t_start + t_up + b.hold_s, b.t_end]
            knots_u += [0.0, b.cable_max_mm, b.cable_max_mm, 0.0]
        knots_t.append(max(self.duration_s, knots_t[-1]) + 1.0)
        knots_u.append(0.0)
        return np.interp(np.asarray(t, dtype=np.float64), knots_t, knots_u)


@dataclass(frozen=True)
class PlacementParams:
    """Where each placement's obstacle sits (see :func:`gtkit.sim.mechanics.place_obstacle`).

    Attributes:
        s_contact_mm: arc length of first contact, mm, per ``base``/``centre``/``tip`` [E]
            (rig-model: base 5-8, centre 15-20, tip 28-32 mm).
        onset_fraction: fraction of full travel at which contact starts [E].
        jitter_mm: uniform jitter of ``s_contact_mm`` per recording seed, mm [E].
        radius_mm: obstacle radius, mm [P].
    """

    s_contact_mm: tuple = (6.5, 17.5, 30.0)
    onset_fraction: tuple = (0.3, 0.12, 0.55)
    jitter_mm: float = 0.5
    radius_mm: float = 10.0


@dataclass(frozen=True)
class ProtocolParams:
    """Protocol parameters; ``*_paper`` / ``*_sample`` fields are per preset.

    Attributes:
        ood_placements: placements held out of training [P] (configurable; the paper names
            them inconsistently).
        cable_max_mm: full travel [P] (5).
        speed_min_mm_s, speed_max_mm_s: cable speed range [P] (0.1-0.4).
        rest_s: rest at zero before and after each bend, s [E] (reference state: 1-2 s
            needed).
        hold_s: hold at the peak, s [E].
        max_bends_per_run: bends per run before a new run starts.
        train_bends_paper: training bends per experiment (59 in all) [P]/[D].
        test_bends_paper: test bends per experiment (about 38 k samples in all) [P]/[D].
        train_bends_sample, test_bends_sample: the same for ``sample``.
        sample_speed_mm_s: the sample preset's bends run at this speed (fast, to stay small).
        sample_rest_s, sample_hold_s: rest and hold of the sample preset, s.
        sample_freespace_sides: tendon sides of the sample's free-space bends (placements
            already bend both ways).
        clip_experiment: the experiment of the rendered clip run.
        clip_frames: camera frames of the clip (about 3 s at 15 Hz).
        clip_start_cable_mm: the cable displacement at which the clip's cameras start.
        placement: :class:`PlacementParams`.
    """

    ood_placements: tuple = PAPER_OOD
    cable_max_mm: float = 5.0
    speed_min_mm_s: float = 0.1
    speed_max_mm_s: float = 0.4
    rest_s: float = 4.0
    hold_s: float = 2.0
    max_bends_per_run: int = 5
    # freespace counts are per tendon side; placements bend toward their own side.
    train_bends_paper: tuple = (
        ("freespace", 10),
        ("base_left", 10),
        ("base_right", 10),
        ("centre_left", 10),
        ("centre_right", 10),
        ("tip_left", 10),
        ("tip_right", 9),
    )
    test_bends_paper: tuple = (
        ("freespace", 4),
        ("base_left", 5),
        ("base_right", 5),
        ("centre_left", 5),
        ("centre_right", 5),
        ("tip_left", 5),
        ("tip_right", 5),
    )
    train_bends_sample: tuple = (
        ("freespace", 1),
        ("base_right", 1),
        ("centre_right", 1),
        ("tip_left", 1),
        ("tip_right", 1),
    )
    sample_freespace_sides: tuple = ("left",)
    test_bends_sample: tuple = (
        ("freespace", 1),
        ("centre_left", 1),
        ("centre_right", 1),
        ("tip_left", 1),
    )
    sample_speed_mm_s: float = 0.4
    sample_rest_s: float = 1.0
    sample_hold_s: float = 0.0
    clip_experiment: str = "base_left"
    clip_frames: int = 16
    clip_start_cable_mm: float = 3.0
    placement: PlacementParams = PlacementParams()

    def __post_init__(self) -> None:
        for name in self.ood_placements:
            if name not in EXPERIMENTS or name == "freespace":
                raise ConfigError(f"protocol.ood_placements: {name!r} is not a placement")
        if not 0 < self.speed_min_mm_s <= self.speed_max_mm_s:
            raise ConfigError("protocol: need 0 < speed_min_mm_s <= speed_max_mm_s")
        if self.clip_experiment not in EXPERIMENTS:
            raise ConfigError(
                f"protocol.clip_experiment: unknown experiment {self.clip_experiment!r}"
            )


def experiment_side(experiment: str) -> str | None:
    """The obstacle side of a placement (``left``/``right``), None for free space."""
    if experiment == "freespace":
        return None
    if experiment not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {experiment!r}")
    return experiment.rsplit("_", 1)[1]


def placement_location(experiment: str) -> str:
    """``base``, ``centre`` or ``tip`` of a placement."""
    return experiment.rsplit("_", 1)[0]


def _speeds(n: int, params: ProtocolParams, rng: np.random.Generator) -> np.ndarray:
    # Evenly spaced in 1/v (so bend durations are evenly spread), in a shuffled order.
    inv = np.linspace(1.0 / params.speed_max_mm_s, 1.0 / params.speed_min_mm_s, max(n, 1))
    if n == 1:
        inv = np.array([2.0 / (params.speed_min_mm_s + params.speed_max_mm_s)])
    return 1.0 / rng.permutation(inv)[:n]


def _make_bends(
    speeds: np.ndarray,
    tendon: str,
    params: ProtocolParams,
    rest: float,
    hold: float,
    t0: float = 0.0,
) -> tuple[tuple[Bend, ...], float]:
    bends, t = [], t0 + rest
    for v in speeds:
        t_up = params.cable_max_mm / v
        b = Bend(
            t_start=t,
            t_peak=t + t_up,
            t_end=t + 2 * t_up + hold,
            cable_max_mm=params.cable_max_mm,
            speed_mm_s=float(v),
            direction=tendon,
            hold_s=hold,
        )
        bends.append(b)
        t = b.t_end + rest
    return tuple(bends), t


def build_protocol(
    preset: str, seed: int, params: ProtocolParams = ProtocolParams()
) -> list[RunSpec]:
    """The runs of a recording, in order.

    Args:
        preset: ``sample`` or ``paper``.
        seed: the recording seed (draws bend speeds and their order).
        params: :class:`ProtocolParams`.
    Returns:
        The :class:`RunSpec` list: training runs, then test runs, then the clip run.
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9807]))
    paper = preset == "paper"
    rest = params.rest_s if paper else params.sample_rest_s
    hold = params.hold_s if paper else params.sample_hold_s
    plan = {
        "train": params.train_bends_paper if paper else params.train_bends_sample,
        "test": params.test_bends_paper if paper else params.test_bends_sample,
    }
    counters: dict[str, int] = {}
    runs: list[RunSpec] = []
    for split in ("train", "test"):
        for experiment, n_bends in plan[split]:
            if experiment not in EXPERIMENTS:
                raise ConfigError(f"protocol: unknown experiment {experiment!r}")
            ood = experiment in params.ood_placements
            if split == "train" and ood:
                continue  # held out: never seen in training
            if experiment == "freespace":
                sides = ("left", "right") if paper else tuple(params.sample_freespace_sides)
            else:
                sides = (experiment_side(experiment),)
            for tendon in sides:
                n = int(n_bends)
                if paper:
                    speeds = _speeds(n, params, rng)
                else:
                    speeds = np.full(n, params.sample_speed_mm_s)
                for k in range(0, n, params.max_bends_per_run):
                    chunk = speeds[k : k + params.max_bends_per_run]
                    bends, duration = _make_bends(chunk, tendon, params, rest, hold)
                    counters[experiment] = counters.get(experiment, 0) + 1
                    runs.append(
                        RunSpec(
                            name=f"{experiment}_{counters[experiment]:02d}",
                            experiment=experiment,
                            split=split,
                            ood=ood,
                            tendon=tendon,
                            bends=bends,
                            duration_s=duration,
                            camera_window=(0.0, duration),
                        )
                    )
    runs.append(_clip_run(params, counters, rng, rest, hold))
    return runs


def _clip_run(
    params: ProtocolParams,
    counters: dict[str, int],
    rng: np.random.Generator,
    rest: float,
    hold: float,
) -> RunSpec:
    # A full bend logged by the FBG (so the clip has its own reference state), while the
    # cameras record a short clip during loading, as contact builds up.
    experiment = params.clip_experiment
    side = experiment_side(experiment) or "left"
    v = params.speed_max_mm_s
    bends, duration = _make_bends(np.array([v]), side, params, rest, hold)
    t_cam = bends[0].t_start + params.clip_start_cable_mm / v
    t_end_cam = t_cam + (params.clip_frames - 0.5) / 15.0
    n = params.clip_frames
    # Hard cases in separate spans so each one is seen on its own, then mixed with motion.
    span = max(n // 9, 2)
    cases = []
    for i, case in enumerate(HARD_CASES):
        first = int((2 * i + 1) * n / (2 * len(HARD_CASES) + 1))
        cases.append((first, span, case))
    counters[experiment] = counters.get(experiment, 0) + 1
    del rng  # the clip is fully determined by the parameters
    return RunSpec(
        name=f"{experiment}_{counters[experiment]:02d}",
        experiment=experiment,
        split="test",
        ood=experiment in params.ood_placements,
        tendon=side,
        bends=bends,
        duration_s=duration,
        camera_window=(t_cam, t_end_cam),
        render_designated=True,
        hard_cases=tuple(cases),
    )


def hard_case_of(run: RunSpec, frame_index: int) -> str:
    """The hard case (``""`` if none) of camera frame ``frame_index`` (0-based) of ``run``."""
    for first, n, case in run.hard_cases:
        if first <= frame_index < first + n:
            return case
    return ""
