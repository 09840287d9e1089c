"""Quasi-static mechanics of the planar, tendon-driven notched continuum manipulator (CDM).

Model (see ``docs/simulator.md`` for parameters and their sources):

* **Pseudo-rigid-body chain** (Howell, *Compliant Mechanisms*, 2001; used for notched CDMs by
  Kutzer et al., ICRA 2011): 27 revolute joints, one per notch, at arc lengths ``s_j`` whose
  pitch tapers from base to tip, joined by rigid links. Joint ``j`` has rotational stiffness
  ``k_j = k_base (t_j / t_base)^3`` because a flexure's bending stiffness ``E w t^3 / 12`` goes
  with the cube of its thickness ``t_j`` (tapering 0.6 -> 0.4 mm base -> tip).
* **Tendon** at offset ``d`` from the neutral axis, on the left or right, anchored at the tip:
  bending a joint by ``theta`` toward the tendon shortens its path by ``d * theta``. The motor
  displacement passes through a **play (backlash) operator** (Krasnosel'skii & Pokrovskii,
  *Systems with Hysteresis*, 1989) and a **slack** dead band, giving the effective cable
  displacement ``u``; the cable is a linear spring (``k_c``) that can only pull, so its
  energy is ``1/2 k_c max(0, u - d sum(theta))^2``.
* **Contact**: rigid vertical cylinders (radius 10 mm) on the table; the tube (radius 3 mm)
  may touch but never penetrate them, so every point of the centreline keeps a distance
  ``>= R_obstacle + r_tube`` from the cylinder axis. Contact is frictionless.
* **Equilibrium** is the minimum of the elastic plus cable energy subject to non-penetration,
  found by SLSQP (Kraft, 1988) with analytic gradients, warm-started from the previous load
  step so paths stay continuous. Without contact the minimum has a closed form.

Because the cable moves slowly, the shape is a function of the effective cable displacement
``u`` alone (per tendon side and obstacle): :class:`ShapeTable` precomputes it on a fine grid
of ``u`` and interpolates, which makes paper-scale recordings fast. Hysteresis of shape vs.
*motor* displacement comes from the play operator, :func:`effective_cable`.

Frames: chain coordinates are the bench plane (mm): base at the origin, straight CDM along
``+y``, ``+x`` to the CDM's right. Joint angles are positive counter-clockwise seen from the
cameras (``+z``), i.e. toward the left (``-x``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError

SIDES = ("left", "right")


@dataclass(frozen=True)
class MechanicsParams:
    """Parameters of the CDM mechanics. Tags as in ``shared/rig-model.md``: [P] paper,
    [S] public source, [D] derived, [E] engineering estimate.

    Attributes:
        length_mm: bendable length, mm [P]/[S] (35).
        n_joints: notch joints [S] (27).
        pitch_base_mm, pitch_tip_mm: notch pitch at base and tip, mm [S]; scaled to fill
            ``length_mm``.
        thickness_base_mm, thickness_tip_mm: flexure thickness, mm [D] (0.6 -> 0.4).
        joint_stiffness_base_nmm: rotational stiffness of the base flexure, N mm/rad [E].
        tendon_offset_mm: tendon offset from the neutral axis, mm [D] (2.2).
        cable_stiffness_n_per_mm: series stiffness of cable plus sheath, N/mm [E]; chosen with
            the slack and play so that 5 mm of motor travel gives about 81 deg [P].
        cable_slack_mm: slack taken up before the cable pulls, mm [E].
        cable_play_mm: half-width of the backlash (play) operator, mm [E]. Slightly larger
            than the slack, so a small residual bend (about 1 deg) remains after unloading
            (rig-model: "residual bend of 0-3 deg after a bend").
        tube_radius_mm: outer radius of the tube, mm [P] (3).
        notch_fraction: fraction of the pitch over which a notch's rotation is spread when
            mean curvatures over a grating are computed [E].
        travel_max_mm: largest motor displacement the shape tables cover, mm.
        grid_step_mm: step of the effective-cable grid of :class:`ShapeTable`, mm.
        contact_margin_mm: extra clearance the solver keeps from an obstacle, mm (absorbs
            interpolation between grid shapes, which is second order in the step).
        link_samples: points per link checked against obstacles in addition to the joints
            (chord sagitta between samples is below 1e-3 mm for a 13 mm radius).
    """

    length_mm: float = 35.0
    n_joints: int = 27
    pitch_base_mm: float = 1.32
    pitch_tip_mm: float = 1.13
    thickness_base_mm: float = 0.6
    thickness_tip_mm: float = 0.4
    joint_stiffness_base_nmm: float = 1000.0
    tendon_offset_mm: float = 2.2
    cable_stiffness_n_per_mm: float = 9.5
    cable_slack_mm: float = 0.25
    cable_play_mm: float = 0.3
    tube_radius_mm: float = 3.0
    notch_fraction: float = 0.5
    travel_max_mm: float = 5.2
    grid_step_mm: float = 0.01
    contact_margin_mm: float = 0.002
    link_samples: int = 4

    def __post_init__(self) -> None:
        if self.n_joints < 2 or self.length_mm <= 0:
            raise ConfigError("mechanics: need n_joints >= 2 and length_mm > 0")
        if min(self.thickness_base_mm, self.thickness_tip_mm, self.tendon_offset_mm) <= 0:
            raise ConfigError("mechanics: thicknesses and tendon_offset_mm must be > 0")
        if self.cable_stiffness_n_per_mm <= 0 or self.joint_stiffness_base_nmm <= 0:
            raise ConfigError("mechanics: stiffnesses must be > 0")
        if self.cable_play_mm < 0 or self.cable_slack_mm < 0 or self.grid_step_mm <= 0:
            raise ConfigError("mechanics: play, slack must be >= 0 and grid_step_mm > 0")


@dataclass(frozen=True)
class Obstacle:
    """A rigid vertical cylinder on the table.

    Attributes:
        centre: ``(2,)`` bench-plane centre (x, y), mm.
        radius_mm: outer radius, mm.
    """

    centre: tuple[float, float]
    radius_mm: float = 10.0


def side_sign(side: str) -> float:
    """+1 for a left tendon (bends counter-clockwise, toward -x), -1 for right."""
    if side == "left":
        return 1.0
    if side == "right":
        return -1.0
    raise ConfigError(f"tendon side must be 'left' or 'right', got {side!r}")


def play_operator(u: np.ndarray, half_width: float, y0: float = 0.0) -> np.ndarray:
    """Play (backlash) hysteresis operator, ``y_i = clip(y_{i-1}, u_i - r, u_i + r)``.

    Args:
        u: ``(M,)`` input (motor displacement, mm), sampled finely enough that its monotone
            pieces are resolved (it is evaluated exactly on each monotone run).
        half_width: ``r``, mm.
        y0: output before the first sample, mm.
    Returns:
        ``(M,)`` output, mm.
    """
    u = np.asarray(u, dtype=np.float64)
    y = np.empty_like(u)
    if u.size == 0:
        return y
    r = float(half_width)
    # On a non-decreasing run y = max(y_start, u - r); on a non-increasing run
    # y = min(y_start, u + r): exact and vectorised, only the run boundaries are sequential.
    du = np.diff(u)
    sign = np.sign(du)
    # Zero steps inherit the previous direction so flat holds do not split runs.
    nz = np.flatnonzero(sign)
    if nz.size == 0:
        y[:] = np.clip(y0, u[0] - r, u[0] + r)
        return y
    filled = sign.copy()
    idx = np.maximum.accumulate(np.where(sign != 0, np.arange(sign.size), 0))
    filled = sign[idx]
    filled[: nz[0]] = sign[nz[0]]
    breaks = np.flatnonzero(np.diff(filled)) + 1  # index into du where direction changes
    starts = np.concatenate([[0], breaks + 0])
    ends = np.concatenate([breaks, [du.size]])
    y_prev = float(np.clip(y0, u[0] - r, u[0] + r))
    y[0] = y_prev
    for a, b in zip(starts, ends, strict=True):
        seg = u[a + 1 : b + 1]
        if filled[a] > 0:
            out = np.maximum(y_prev, seg - r)
        else:
            out = np.minimum(y_prev, seg + r)
        y[a + 1 : b + 1] = out
        if out.size:
            y_prev = float(out[-1])
    return y


def effective_cable(motor_mm: np.ndarray, params: MechanicsParams, y0: float = 0.0) -> np.ndarray:
    """Effective cable displacement ``u`` (mm) from the motor displacement ``(M,)`` mm.

    Play operator, then the slack dead band: ``u = max(0, play(motor) - slack)``.
    """
    y = play_operator(motor_mm, params.cable_play_mm, y0)
    return np.maximum(0.0, y - params.cable_slack_mm)


class Cdm:
    """The pseudo-rigid-body chain of one CDM.

    Attributes:
        params: the :class:`MechanicsParams`.
        s_joint: ``(n,)`` joint arc lengths, mm.
        pitch: ``(n,)`` notch pitches, mm.
        thickness: ``(n,)`` flexure thicknesses, mm.
        stiffness: ``(n,)`` joint stiffnesses, N mm/rad.
        link_len: ``(n + 1,)`` link lengths base->joint 1, ..., joint n->tip, mm.
        s_vertex: ``(n + 2,)`` arc length of the chain's vertices (base, joints, tip), mm.
    """

    def __init__(self, params: MechanicsParams = MechanicsParams()) -> None:
        self.params = params
        n = params.n_joints
        pitch = np.linspace(params.pitch_base_mm, params.pitch_tip_mm, n)
        pitch *= params.length_mm / pitch.sum()
        self.pitch = pitch
        self.s_joint = np.cumsum(pitch) - pitch / 2.0
        frac = self.s_joint / params.length_mm
        self.thickness = (
            params.thickness_base_mm + (params.thickness_tip_mm - params.thickness_base_mm) * frac
        )
        self.stiffness = (
            params.joint_stiffness_base_nmm * (self.thickness / params.thickness_base_mm) ** 3
        )
        self.s_vertex = np.concatenate([[0.0], self.s_joint, [params.length_mm]])
        self.link_len = np.diff(self.s_vertex)
        self.compliance = float(np.sum(1.0 / self.stiffness))
        # Constraint sample points: every vertex except the clamped base plus interior link
        # points; (link index, fraction along the link).
        k = max(0, int(params.link_samples))
        fr = [(i, f) for i in range(n + 1) for f in (np.arange(1, k + 2) / (k + 1))]
        self._c_link = np.array([i for i, _ in fr], dtype=np.int64)
        self._c_frac = np.array([f for _, f in fr])

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.params.n_joints

    # ----------------------------------------------------------------- kinematics
    def headings(self, theta: np.ndarray) -> np.ndarray:
        """Link headings from +x, rad: ``(..., n + 1)`` for ``theta`` ``(..., n)`` rad."""
        theta = np.asarray(theta, dtype=np.float64)
        zero = np.zeros(theta.shape[:-1] + (1,))
        return np.pi / 2.0 + np.concatenate([zero, np.cumsum(theta, axis=-1)], axis=-1)

    def vertices(self, theta: np.ndarray) -> np.ndarray:
        """Chain vertices (base, joints 1..n, tip) in the bench plane.

        Args:
            theta: ``(..., n)`` joint angles, rad.
        Returns:
            ``(..., n + 2, 2)`` mm.
        """
        psi = self.headings(theta)
        steps = np.stack([self.link_len * np.cos(psi), self.link_len * np.sin(psi)], axis=-1)
        zero = np.zeros(steps.shape[:-2] + (1, 2))
        return np.concatenate([zero, np.cumsum(steps, axis=-2)], axis=-2)

    def points_at(self, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Centreline points at arc lengths ``s`` ``(P,)`` mm: ``(..., P, 2)`` mm.

        The PRB centreline is the polyline through :meth:`vertices`, so this interpolation is
        exact, not an approximation.
        """
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.params.length_mm)
        v = self.vertices(theta)
        link = np.clip(np.searchsorted(self.s_vertex, s, side="right") - 1, 0, self.n)
        frac = (s - self.s_vertex[link]) / self.link_len[link]
        a = v[..., link, :]
        b = v[..., link + 1, :]
        return a + frac[:, None] * (b - a)

    def tip_angle(self, theta: np.ndarray) -> np.ndarray:
        """Tip angle (rotation of the tip tangent), rad: ``(...)`` for ``theta`` ``(..., n)``."""
        return np.sum(np.asarray(theta), axis=-1)

    def tangent_angle(self, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Tangent rotation at arc lengths ``s`` ``(P,)`` with each joint's rotation spread
        uniformly over its notch (width ``notch_fraction * pitch``): ``(..., P)`` rad."""
        return np.asarray(theta) @ self._spread(np.asarray(s, dtype=np.float64)).T

    def _spread(self, s: np.ndarray) -> np.ndarray:
        w = self.params.notch_fraction * self.pitch
        lo = self.s_joint - w / 2.0
        return np.clip((s[:, None] - lo[None, :]) / w[None, :], 0.0, 1.0)  # (P, n)

    def mean_curvature_matrix(self, centres_mm: np.ndarray, length_mm: float) -> np.ndarray:
        """Linear map from joint angles to the mean curvature over windows (gratings).

        Mean curvature over ``[a, b]`` is ``(phi(b) - phi(a)) / (b - a)`` with ``phi`` from
        :meth:`tangent_angle`.

        Args:
            centres_mm: ``(G,)`` window centres, mm of arc length.
            length_mm: window length, mm.
        Returns:
            ``(G, n)`` matrix, 1/mm per rad: ``kappa (..., G) = theta (..., n) @ A.T``.
        """
        c = np.asarray(centres_mm, dtype=np.float64)
        return (self._spread(c + length_mm / 2.0) - self._spread(c - length_mm / 2.0)) / length_mm

    # ----------------------------------------------------------------- statics
    def free_solution(self, u_eff: float, side: str) -> tuple[np.ndarray, float]:
        """Closed-form free-space equilibrium.

        Stationarity gives ``k_j theta_j = sigma T d`` with ``T = k_c max(0, u - d phi)``;
        hence ``T = k_c u / (1 + k_c d^2 C)``, ``C = sum 1/k_j``.

        Returns:
            ``(theta (n,) rad, tension N)``.
        """
        p = self.params
        sig = side_sign(side)
        d, kc = p.tendon_offset_mm, p.cable_stiffness_n_per_mm
        tension = kc * max(0.0, float(u_eff)) / (1.0 + kc * d * d * self.compliance)
        return sig * tension * d / self.stiffness, tension

    def tension(self, theta: np.ndarray, u_eff: np.ndarray, side: str) -> np.ndarray:
        """Cable tension, N, ``(...)``: ``k_c max(0, u - sigma d sum(theta))``."""
        p = self.params
        short = side_sign(side) * p.tendon_offset_mm * np.sum(np.asarray(theta), axis=-1)
        return p.cable_stiffness_n_per_mm * np.maximum(0.0, np.asarray(u_eff) - short)

    def _constraint_points(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = self.vertices(theta)  # (n+2, 2)
        a = v[self._c_link]
        b = v[self._c_link + 1]
        return a + self._c_frac[:, None] * (b - a), v

    def clearance(self, theta: np.ndarray, obstacle: Obstacle) -> float:
        """Smallest distance from the obstacle axis to the centreline polyline minus
        ``R_obstacle + r_tube``, mm (negative = penetration). Exact for the polyline."""
        v = self.vertices(theta)
        return float(
            segment_distance(v, np.asarray(obstacle.centre)).min()
            - obstacle.radius_mm
            - self.params.tube_radius_mm
        )

    def solve(
        self,
        u_eff: float,
        side: str,
        obstacle: Obstacle | None = None,
        theta0: np.ndarray | None = None,
    ) -> tuple[np.ndarray, float]:
        """Equilibrium shape for one effective cable displacement.

        Args:
            u_eff: effective cable displacement, mm.
            side: tendon side, "left" or "right".
            obstacle: optional rigid cylinder.
            theta0: ``(n,)`` warm start (the previous load step), rad.
        Returns:
            ``(theta (n,) rad, tension N)``.
        """
        theta, tension, _ = self._step(u_eff, side, obstacle, theta0, None)
        return theta, tension

    def _step(
        self,
        u_eff: float,
        side: str,
        obstacle: Obstacle | None,
        theta0: np.ndarray | None,
        lam0: np.ndarray | None,
    ) -> tuple[np.ndarray, float, np.ndarray | None]:
        theta_free, t_free = self.free_solution(u_eff, side)
        if obstacle is None:
            return theta_free, t_free, None
        if self.clearance(theta_free, obstacle) >= self.params.contact_margin_mm:
            return theta_free, t_free, None
        start = theta_free if theta0 is None else theta0
        theta, lam = self._solve_contact(u_eff, side, obstacle, start, lam0)
        return theta, float(self.tension(theta, u_eff, side)), lam

    def _solve_contact(
        self,
        u_eff: float,
        side: str,
        obstacle: Obstacle,
        theta0: np.ndarray,
        lam0: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Energy minimum under non-penetration by an augmented Lagrangian.

        Method of multipliers (Hestenes 1969; Powell 1969; Nocedal & Wright, *Numerical
        Optimization*, ch. 17.4) with a semi-smooth Gauss-Newton inner solve and Armijo
        backtracking. The inequality ``g_i(theta) >= 0`` (clearance of sample point ``i``)
        holds to 1e-8 mm at exit; the multipliers ``lam`` are the contact forces (N) at the
        sample points. A dense SLSQP on the same problem was 100x slower (its QP is
        re-factorised from scratch every iteration).

        Returns:
            ``(theta (n,) rad, lam (P,) N)``.
        """
        p = self.params
        sig = side_sign(side)
        d, kc, k = p.tendon_offset_mm, p.cable_stiffness_n_per_mm, self.stiffness
        c = np.asarray(obstacle.centre, dtype=np.float64)
        need = obstacle.radius_mm + p.tube_radius_mm + p.contact_margin_mm
        link, frac = self._c_link, self._c_frac
        mask = np.arange(1, self.n + 1)[None, :] <= link[:, None]
        rho = 1.0e4  # N/mm: penalty stiffness, about 10x the chain's lateral stiffness

        def gaps(th: np.ndarray, with_jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
            v = self.vertices(th)
            pts = v[link] + frac[:, None] * (v[link + 1] - v[link])
            rel = pts - c
            dist = np.hypot(rel[:, 0], rel[:, 1])
            if not with_jac:
                return dist - need, None
            unit = rel / dist[:, None]
            # d p / d theta_j = z x (p - q_j) for the joints j proximal to p.
            dx = pts[:, None, 0] - v[None, 1 : self.n + 1, 0]
            dy = pts[:, None, 1] - v[None, 1 : self.n + 1, 1]
            return dist - need, np.where(mask, unit[:, 0:1] * (-dy) + unit[:, 1:2] * dx, 0.0)

        def merit(th: np.ndarray, lam: np.ndarray) -> float:
            stretch = max(0.0, u_eff - sig * d * th.sum())
            g, _ = gaps(th, False)
            f = np.maximum(0.0, lam - rho * g)
            return (
                0.5 * np.dot(k * th, th) + 0.5 * kc * stretch**2 + np.sum(f**2 - lam**2) / (2 * rho)
            )

        theta = np.asarray(theta0, dtype=np.float64).copy()
        lam = np.zeros(link.size) if lam0 is None else np.asarray(lam0, dtype=np.float64).copy()
        for _outer in range(60):
            for _inner in range(50):
                stretch = u_eff - sig * d * theta.sum()
                taut = stretch > 0.0
                g, jac = gaps(theta, True)
                force = np.maximum(0.0, lam - rho * g)
                grad = k * theta - (kc * stretch * sig * d if taut else 0.0) - jac.T @ force
                act = force > 0.0
                hess = np.diag(k) + rho * jac[act].T @ jac[act]
                if taut:
                    hess += kc * d * d
                step = -np.linalg.solve(hess, grad)
                m0 = merit(theta, lam)
                slope = float(grad @ step)
                alpha = 1.0
                while alpha > 1e-6 and merit(theta + alpha * step, lam) > m0 + 1e-4 * alpha * slope:
                    alpha *= 0.5
                theta = theta + alpha * step
                if np.max(np.abs(alpha * step)) < 1e-12:
                    break
            g, _ = gaps(theta, False)
            lam = np.maximum(0.0, lam - rho * g)
            if g.min() > -1e-8 and np.max(np.abs(np.minimum(g, lam / rho))) < 1e-8:
                break
        if not np.all(np.isfinite(theta)) or gaps(theta, False)[0].min() < -1e-6:
            raise RuntimeError(
                f"contact solve did not converge at u = {u_eff:.4f} mm ({side}, obstacle at {c})"
            )
        return theta, lam


def segment_distance(vertices: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Distance from ``point`` ``(2,)`` to each segment of a polyline ``(..., V, 2)``:
    ``(..., V - 1)`` mm."""
    a = vertices[..., :-1, :]
    b = vertices[..., 1:, :]
    ab = b - a
    ap = point - a
    t = np.clip(np.sum(ap * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0, 1)
    closest = a + t[..., None] * ab
    return np.linalg.norm(point - closest, axis=-1)


@dataclass
class ShapeTable:
    """Equilibrium shapes on a grid of the effective cable displacement, for one tendon side
    and one (or no) obstacle; linear interpolation in between.

    Attributes:
        cdm: the chain.
        side: tendon side.
        obstacle: the obstacle or None.
        u_grid: ``(G,)`` effective cable displacement, mm.
        theta: ``(G, n)`` joint angles, rad.
        tension: ``(G,)`` N.
        clearance: ``(G,)`` mm (``inf`` without obstacle).
    """

    cdm: Cdm
    side: str
    obstacle: Obstacle | None
    u_grid: np.ndarray
    theta: np.ndarray
    tension: np.ndarray
    clearance: np.ndarray = field(repr=False)

    @classmethod
    def build(
        cls, cdm: Cdm, side: str, obstacle: Obstacle | None = None, u_max: float | None = None
    ) -> ShapeTable:
        """Sweep ``u`` from 0 to ``u_max`` (default: the largest effective displacement that
        ``travel_max_mm`` of motor travel can produce) in ``grid_step_mm`` steps, each solve
        warm-started from the previous one."""
        p = cdm.params
        if u_max is None:
            u_max = max(p.travel_max_mm - p.cable_slack_mm + p.cable_play_mm, p.grid_step_mm)
        g = int(np.ceil(u_max / p.grid_step_mm)) + 1
        u_grid = np.arange(g) * p.grid_step_mm
        theta = np.zeros((g, cdm.n))
        tension = np.zeros(g)
        clear = np.full(g, np.inf)
        prev, lam = None, None
        for i, u in enumerate(u_grid):
            th, tn, lam = cdm._step(float(u), side, obstacle, prev, lam)
            theta[i], tension[i] = th, tn
            if obstacle is not None:
                clear[i] = cdm.clearance(th, obstacle)
            prev = th
        return cls(cdm, side, obstacle, u_grid, theta, tension, clear)

    def _weights(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, self.u_grid[-1])
        x = u / self.cdm.params.grid_step_mm
        i = np.minimum(np.floor(x).astype(np.int64), self.u_grid.size - 2)
        return i, x - i

    def at(self, u_eff: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated state at effective displacements ``u_eff`` ``(M,)`` mm.

        Returns:
            ``(theta (M, n) rad, tension (M,) N, in_contact (M,) bool)``; contact means a
            clearance below 0.01 mm.
        """
        i, w = self._weights(u_eff)
        th = self.theta[i] * (1.0 - w)[:, None] + self.theta[i + 1] * w[:, None]
        tn = self.tension[i] * (1.0 - w) + self.tension[i + 1] * w
        if self.obstacle is None:
            contact = np.zeros(th.shape[0], dtype=bool)
        else:
            cl = self.clearance[i] * (1.0 - w) + self.clearance[i + 1] * w
            contact = cl < 0.01
        return th, tn, contact


def place_obstacle(
    cdm: Cdm, side: str, s_contact_mm: float, onset_fraction: float, radius_mm: float = 10.0
) -> Obstacle:
    """Put an obstacle on the side the CDM bends toward so that contact starts part-way.

    The cylinder is placed tangent to the tube at arc length ``s_contact_mm`` of the
    free-space shape reached at ``onset_fraction`` of full effective travel, on the concave
    side; from there on the mechanics decides where and how the CDM touches it.

    Args:
        cdm: the chain.
        side: tendon side (the obstacle is on this side).
        s_contact_mm: arc length of the first contact, mm.
        onset_fraction: fraction in (0, 1] of the effective travel at which contact starts.
        radius_mm: cylinder radius, mm.
    """
    p = cdm.params
    if not 0.0 < onset_fraction <= 1.0:
        raise ConfigError(f"obstacle onset_fraction must be in (0, 1], got {onset_fraction}")
    if not 0.0 < s_contact_mm <= p.length_mm:
        raise ConfigError(
            f"obstacle s_contact_mm must be in (0, {p.length_mm}], got {s_contact_mm}"
        )
    u_full = p.travel_max_mm - p.cable_slack_mm - p.cable_play_mm
    theta, _ = cdm.free_solution(onset_fraction * u_full, side)
    pt = cdm.points_at(theta, np.array([s_contact_mm]))[0]
    ds = 1e-3
    pa = cdm.points_at(theta, np.array([max(s_contact_mm - ds, 0.0)]))[0]
    pb = cdm.points_at(theta, np.array([min(s_contact_mm + ds, p.length_mm)]))[0]
    e = (pb - pa) / np.linalg.norm(pb - pa)
    normal = side_sign(side) * np.array([-e[1], e[0]])  # toward the bending (concave) side
    centre = pt + normal * (radius_mm + p.tube_radius_mm)
    return Obstacle(centre=(float(centre[0]), float(centre[1])), radius_mm=float(radius_mm))
