"""Specifications of the CDM mechanics (gtkit.sim.mechanics)."""

from __future__ import annotations

import numpy as np
import pytest

from gtkit.errors import ConfigError
from gtkit.sim.mechanics import (
    Cdm,
    MechanicsParams,
    Obstacle,
    ShapeTable,
    effective_cable,
    place_obstacle,
    play_operator,
    segment_distance,
)
from gtkit.sim.protocol import PlacementParams

CDM = Cdm()
PLACE = PlacementParams()
LOC = {"base": 0, "centre": 1, "tip": 2}


def _obstacle(loc: str, side: str) -> Obstacle:
    i = LOC[loc]
    return place_obstacle(CDM, side, PLACE.s_contact_mm[i], PLACE.onset_fraction[i])


@pytest.fixture(scope="module")
def tables() -> dict:
    out = {"freespace": ShapeTable.build(CDM, "left")}
    for loc in LOC:
        for side in ("left", "right"):
            out[f"{loc}_{side}"] = ShapeTable.build(CDM, side, _obstacle(loc, side))
    return out


def _tip_deg(table: ShapeTable, motor: np.ndarray) -> np.ndarray:
    theta, _, _ = table.at(effective_cable(motor, CDM.params))
    return np.degrees(CDM.tip_angle(theta))


LOAD = np.linspace(0.0, 5.0, 501)
CYCLE = np.concatenate([LOAD, LOAD[::-1][1:]])


def test_free_space_tip_angle_at_5mm_is_81_deg(tables):
    tip = _tip_deg(tables["freespace"], LOAD)[-1]
    assert 77.0 <= tip <= 85.0  # paper: 81 deg at 5 mm, the issue allows +-4


def test_tip_angle_grows_monotonically_with_cable(tables):
    for name, table in tables.items():
        tip = np.abs(_tip_deg(table, LOAD))
        assert np.all(np.diff(tip) >= -1e-9), name
        assert tip[-1] > 45.0, name  # every placement still bends substantially


def test_loading_and_unloading_differ(tables):
    tip = _tip_deg(tables["freespace"], CYCLE)
    up, down = tip[250], tip[-251]  # motor at 2.5 mm on the way up and the way down
    assert down - up > 5.0  # play shifts the unloading branch by 2 * play of cable
    # The unloading branch returns to a small residual bend (rig-model: 0-3 deg).
    assert 0.0 < tip[-1] < 3.0
    assert tip[0] == 0.0


def test_play_operator_matches_its_sequential_definition():
    rng = np.random.default_rng(3)
    knots = np.cumsum(rng.uniform(-1, 1, 12))
    u = np.interp(np.linspace(0, 11, 2000), np.arange(12), knots)
    u[500:520] = u[500]  # a hold must not break the runs
    r, y0 = 0.3, 0.1
    expected, y = np.empty_like(u), y0
    for i, v in enumerate(u):
        y = min(max(y, v - r), v + r)
        expected[i] = y
    np.testing.assert_allclose(play_operator(u, r, y0), expected, atol=1e-12)


def test_free_space_closed_form_is_the_energy_minimum():
    from scipy.optimize import minimize

    p = CDM.params
    u = 3.0
    theta, tension = CDM.free_solution(u, "left")

    def energy(th):
        stretch = max(0.0, u - p.tendon_offset_mm * th.sum())
        return 0.5 * np.dot(CDM.stiffness * th, th) + 0.5 * p.cable_stiffness_n_per_mm * stretch**2

    res = minimize(energy, np.zeros(CDM.n), method="BFGS", options={"gtol": 1e-10})
    np.testing.assert_allclose(theta, res.x, atol=1e-6)
    assert tension == pytest.approx(CDM.tension(theta, u, "left"), rel=1e-9)
    # Stiffness tapers with thickness^3, so the tip joints bend most.
    assert theta[-1] / theta[0] == pytest.approx((0.6 / 0.4) ** 3, rel=0.05)


def test_contact_solution_agrees_with_an_independent_slsqp_solve():
    from scipy.optimize import minimize

    p = CDM.params
    obstacle = _obstacle("centre", "left")
    u = 4.0
    theta, _ = CDM.solve(u, "left", obstacle)
    c = np.asarray(obstacle.centre)
    s = np.linspace(0, p.length_mm, 400)

    def energy(th):
        stretch = max(0.0, u - p.tendon_offset_mm * th.sum())
        return 0.5 * np.dot(CDM.stiffness * th, th) + 0.5 * p.cable_stiffness_n_per_mm * stretch**2

    def gap(th):
        return np.linalg.norm(CDM.points_at(th, s) - c, axis=1) - 13.0 - p.contact_margin_mm

    res = minimize(
        energy,
        theta * 0.9,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": gap}],
        options={"maxiter": 300},
    )
    assert res.success
    # Same minimum (SLSQP on 400 dense points, ours on the sampled polyline).
    assert energy(theta) == pytest.approx(energy(res.x), rel=2e-4)
    np.testing.assert_allclose(np.degrees(theta.sum()), np.degrees(res.x.sum()), atol=0.2)


def test_no_point_of_the_cdm_penetrates_an_obstacle(tables):
    r_need = 10.0 + CDM.params.tube_radius_mm
    for name, table in tables.items():
        if table.obstacle is None:
            continue
        c = np.asarray(table.obstacle.centre)
        # Grid shapes and shapes interpolated half-way between grid points.
        u = np.concatenate([table.u_grid, table.u_grid[:-1] + 0.5 * CDM.params.grid_step_mm])
        theta, _, contact = table.at(u)
        dist = segment_distance(CDM.vertices(theta), c).min(axis=1)
        assert dist.min() >= r_need - 1e-6, name  # exact polyline distance, the tube surface
        assert contact.any(), name  # ... and the obstacle is actually touched


def test_contact_starts_part_way_through_the_bend(tables):
    for name, table in tables.items():
        if table.obstacle is None:
            continue
        _, _, contact = table.at(effective_cable(LOAD, CDM.params))
        first = LOAD[np.argmax(contact)]
        assert 0.5 < first < 4.5, (name, first)
        assert contact[-1], name


def test_centre_obstacle_gives_an_s_bend(tables):
    for side in ("left", "right"):
        theta, _, _ = tables[f"centre_{side}"].at(effective_cable(LOAD, CDM.params)[-1:])
        sign = 1.0 if side == "left" else -1.0
        kappa = sign * theta[0] / CDM.pitch  # signed curvature toward the bending side, 1/mm
        assert kappa[:3].max() < -1e-3  # the first few mm bend the other way
        assert kappa[-5:].min() > 0.03  # the distal part bends hard toward the tendon


def test_free_space_has_no_negative_curvature(tables):
    theta, _, _ = tables["freespace"].at(effective_cable(LOAD, CDM.params)[-1:])
    assert theta.min() > 0


def test_tip_obstacle_lowers_the_tip_angle_and_mirrors(tables):
    free = _tip_deg(tables["freespace"], LOAD)[-1]
    left = _tip_deg(tables["tip_left"], LOAD)[-1]
    right = _tip_deg(tables["tip_right"], LOAD)[-1]
    assert left < free - 3.0  # the mechanics decides how much; it must be lower
    assert right == pytest.approx(-left, abs=0.5)  # placements are mirror images up to jitter


def test_bad_parameters_raise_config_errors():
    with pytest.raises(ConfigError, match="n_joints"):
        MechanicsParams(n_joints=1)
    with pytest.raises(ConfigError, match="tendon side"):
        CDM.free_solution(1.0, "up")
    with pytest.raises(ConfigError, match="onset_fraction"):
        place_obstacle(CDM, "left", 17.5, 0.0)
