//! Constant-curvature arcs through neighbouring markers: the predictor used both to judge a
//! marker's continuity with its neighbours and to substitute a single outlier.
//!
//! Markers sit one per segment at nearly equal arc-length spacing, so a marker's expected arc
//! length is linear in its index; locally the manipulator bends with nearly constant curvature
//! (the paper's substitution rule), so a circle through three neighbours, parametrised by angle
//! linear in the index, predicts the missing one.

use crate::numerics::{add, cross, dot, median, norm, scale, sub, sym_eigen3, Vec3};

/// Least-squares line `value = alpha + beta * index` through three (index, value) samples.
fn fit_linear(idx: [f64; 3], val: [f64; 3]) -> (f64, f64) {
    let mi = idx.iter().sum::<f64>() / 3.0;
    let mv = val.iter().sum::<f64>() / 3.0;
    let sxx: f64 = idx.iter().map(|i| (i - mi).powi(2)).sum();
    let sxy: f64 = idx
        .iter()
        .zip(val.iter())
        .map(|(i, v)| (i - mi) * (v - mv))
        .sum();
    let beta = sxy / sxx;
    (mv - beta * mi, beta)
}

/// The point at index `target` on the circle through three points at indices `idx`
/// (distinct), taking arc length (angle) linear in the index. Nearly collinear points fall back
/// to the straight line (curvature -> 0 is the limit of the arc).
pub fn arc_point(idx: [f64; 3], pts: [Vec3; 3], target: f64) -> Vec3 {
    let (a, b, c) = (pts[0], pts[1], pts[2]);
    let ab = sub(&b, &a);
    let ac = sub(&c, &a);
    let n = cross(&ab, &ac);
    let nn = norm(&n);
    let chord = norm(&ab) * norm(&ac);
    if nn <= 1e-9 * chord.max(1e-300) {
        let mut out = [0.0; 3];
        for (k, o) in out.iter_mut().enumerate() {
            let (al, be) = fit_linear(idx, [a[k], b[k], c[k]]);
            *o = al + be * target;
        }
        return out;
    }
    // Circumcentre: a + (|ac|^2 (n x ab) + |ab|^2 (ac x n)) / (2 |n|^2).
    let t1 = scale(&cross(&n, &ab), dot(&ac, &ac));
    let t2 = scale(&cross(&ac, &n), dot(&ab, &ab));
    let o = [
        a[0] + (t1[0] + t2[0]) / (2.0 * nn * nn),
        a[1] + (t1[1] + t2[1]) / (2.0 * nn * nn),
        a[2] + (t1[2] + t2[2]) / (2.0 * nn * nn),
    ];
    let ra = sub(&a, &o);
    let r = norm(&ra);
    let e1 = scale(&ra, 1.0 / r);
    let e2 = cross(&scale(&n, 1.0 / nn), &e1);
    // Angles measured from a, in the rotation sense a -> b -> c (n's orientation), unwrapped.
    let ang = |p: &Vec3| {
        let d = sub(p, &o);
        let t = dot(&d, &e2).atan2(dot(&d, &e1));
        if t < 0.0 {
            t + std::f64::consts::TAU
        } else {
            t
        }
    };
    let (al, be) = fit_linear(idx, [0.0, ang(&b), ang(&c)]);
    let th = al + be * target;
    let (s, cth) = th.sin_cos();
    [
        o[0] + r * (cth * e1[0] + s * e2[0]),
        o[1] + r * (cth * e1[1] + s * e2[1]),
        o[2] + r * (cth * e1[2] + s * e2[2]),
    ]
}

/// Predict marker `i` (0-based) from its nearest usable neighbours (`pts[j]` Some and not
/// `excluded[j]`), at most three slots away on each side: the mean of the arcs
/// (l2, l1, r1) and (l1, r1, r2) inside the chain, an extrapolated arc (3 nearest on one side)
/// at its ends. `None` when fewer than three usable neighbours are near enough.
pub fn predict(pts: &[Option<Vec3>], excluded: &[bool], i: usize) -> Option<Vec3> {
    predict_with_gain(pts, excluded, i).map(|(p, _)| p)
}

/// Lagrange weights of quadratic interpolation through indices `js` evaluated at `i`: the
/// straight-line limit of the arc predictor, used to scale its noise.
fn lagrange(js: [usize; 3], i: usize) -> [f64; 3] {
    let x = js.map(|v| v as f64);
    let t = i as f64;
    [
        (t - x[1]) * (t - x[2]) / ((x[0] - x[1]) * (x[0] - x[2])),
        (t - x[0]) * (t - x[2]) / ((x[1] - x[0]) * (x[1] - x[2])),
        (t - x[0]) * (t - x[1]) / ((x[2] - x[0]) * (x[2] - x[1])),
    ]
}

/// [`predict`] plus the noise gain of the residual `marker - prediction`: sqrt(1 + sum w^2) for
/// the predictor's weights w on the neighbours (about 1.4 inside the chain, 4.5 when
/// extrapolating to an end), so that residuals of different markers can share one tolerance.
pub fn predict_with_gain(pts: &[Option<Vec3>], excluded: &[bool], i: usize) -> Option<(Vec3, f64)> {
    let usable = |j: usize| pts[j].is_some() && !excluded[j];
    let left: Vec<usize> = (i.saturating_sub(4)..i)
        .rev()
        .filter(|&j| usable(j))
        .take(3)
        .collect();
    let right: Vec<usize> = (i + 1..(i + 5).min(pts.len()))
        .filter(|&j| usable(j))
        .take(3)
        .collect();
    let arc = |js: [usize; 3]| {
        arc_point(
            [js[0] as f64, js[1] as f64, js[2] as f64],
            [
                pts[js[0]].unwrap(),
                pts[js[1]].unwrap(),
                pts[js[2]].unwrap(),
            ],
            i as f64,
        )
    };
    let mut sets: Vec<[usize; 3]> = Vec::new();
    if !left.is_empty() && !right.is_empty() {
        if left.len() >= 2 {
            sets.push([left[1], left[0], right[0]]);
        }
        if right.len() >= 2 {
            sets.push([left[0], right[0], right[1]]);
        }
    }
    if sets.is_empty() {
        if left.len() >= 3 {
            sets.push([left[2], left[1], left[0]]);
        } else if right.len() >= 3 {
            sets.push([right[0], right[1], right[2]]);
        }
    }
    if sets.is_empty() {
        return None;
    }
    let k = sets.len() as f64;
    let mut out = [0.0; 3];
    let mut weights: Vec<(usize, f64)> = Vec::new();
    for js in &sets {
        let p = arc(*js);
        for c in 0..3 {
            out[c] += p[c] / k;
        }
        for (j, w) in js.iter().zip(lagrange(*js, i)) {
            match weights.iter_mut().find(|e| e.0 == *j) {
                Some(e) => e.1 += w / k,
                None => weights.push((*j, w / k)),
            }
        }
    }
    let gain = (1.0 + weights.iter().map(|(_, w)| w * w).sum::<f64>()).sqrt();
    Some((out, gain))
}

/// The plane a chain of markers bends in (the manipulator bends in one plane).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BendPlane {
    /// A point of the plane (the markers' mean), mm.
    pub centre: Vec3,
    /// Unit normal.
    pub normal: Vec3,
    /// RMS distance of the markers from their main axis within the plane, mm: how far the
    /// chain departs from a straight line, i.e. how well it defines the plane.
    pub spread_mm: f64,
    /// RMS distance of the markers from the plane, mm.
    pub rms_mm: f64,
}

/// Least-squares plane through the usable markers (`pts[j]` Some, not `excluded[j]`), refit
/// once without those farther than 3 robust sigmas. None with fewer than four.
pub fn bend_plane(pts: &[Option<Vec3>], excluded: &[bool]) -> Option<BendPlane> {
    let fit = |sel: &[Vec3]| -> Option<BendPlane> {
        if sel.len() < 4 {
            return None;
        }
        let m = sel.len() as f64;
        let mut c = [0.0; 3];
        for q in sel {
            c = add(&c, q);
        }
        let c = scale(&c, 1.0 / m);
        let mut cov = [[0.0; 3]; 3];
        for q in sel {
            let d = sub(q, &c);
            for (i, row) in cov.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v += d[i] * d[j] / m;
                }
            }
        }
        let (w, v) = sym_eigen3(&cov);
        Some(BendPlane {
            centre: c,
            normal: v[2],
            spread_mm: w[1].max(0.0).sqrt(),
            rms_mm: w[2].max(0.0).sqrt(),
        })
    };
    let used: Vec<Vec3> = pts
        .iter()
        .zip(excluded)
        .filter_map(|(q, &e)| q.filter(|_| !e))
        .collect();
    let first = fit(&used)?;
    let dist = |q: &Vec3| dot(&first.normal, &sub(q, &first.centre)).abs();
    let mut d: Vec<f64> = used.iter().map(dist).collect();
    let cut = (3.0 * 1.4826 * median(&mut d).unwrap_or(0.0)).max(1e-9);
    let kept: Vec<Vec3> = used.iter().copied().filter(|q| dist(q) <= cut).collect();
    if kept.len() < used.len() {
        fit(&kept).or(Some(first))
    } else {
        Some(first)
    }
}

/// A marker measured well in one view only: the point on that view's ray (origin `o`, unit
/// direction `d`, mm) where the estimates of its depth along the ray agree best, weighted by
/// their variances: each prior `(point, standard deviation per axis, mm)` (the arc through its
/// neighbours; a stereo point whose other view is less sure) and the chain's bend plane
/// (standard deviation its out-of-plane RMS over the cosine between ray and normal; used only
/// where the chain departs from a straight line by four times that RMS and the ray meets the
/// plane at more than ~12 deg). The view fixes the two directions across the ray, where the arc
/// alone is least sure at a chain's end.
pub fn place_on_ray(o: Vec3, d: Vec3, priors: &[(Vec3, f64)], plane: Option<&BendPlane>) -> Vec3 {
    let (mut num, mut den) = (0.0, 0.0);
    for (q, sd) in priors {
        let w = 1.0 / sd.max(1e-6).powi(2);
        num += w * dot(&sub(q, &o), &d);
        den += w;
    }
    if let Some(pl) = plane {
        let nd = dot(&pl.normal, &d);
        let rms = pl.rms_mm.max(0.005);
        if pl.spread_mm >= 4.0 * rms && nd.abs() > 0.2 {
            let s_plane = dot(&pl.normal, &sub(&pl.centre, &o)) / nd;
            let w = (nd / rms).powi(2);
            num += w * s_plane;
            den += w;
        }
    }
    if den <= 0.0 {
        return o;
    }
    add(&o, &scale(&d, num / den))
}

/// Median of the finite gain-normalised continuity residuals (mm), None without any.
pub fn residual_median(resid: &[f64]) -> Option<f64> {
    let mut r: Vec<f64> = resid.iter().copied().filter(|v| v.is_finite()).collect();
    median(&mut r)
}

/// The continuity tolerance, mm: `k` robust sigmas (1.4826 x the residuals' median `med`), at
/// least `floor_mm`.
pub fn continuity_tolerance(floor_mm: f64, k: f64, med: f64) -> f64 {
    floor_mm.max(k * 1.4826 * med)
}

/// Continuity check of a chain of 3-D markers (mm). Markers already flagged in `flags` (missing
/// in a view, off the epipolar line, far in reprojection) are excluded from every prediction.
/// Iteratively flags the worst marker while it is
///
/// * farther than `max(floor_mm, k * robust sigma)` from the arc through its neighbours
///   (sigma = 1.4826 * median absolute residual of the frame), or
/// * breaks the spacing: every spacing to an unflagged neighbour deviates from the frame's
///   median spacing by more than `spacing_tol` (relative),
///
/// stopping after `limit` flags (more than that rejects the frame anyway).
/// Returns the gain-normalised residual (mm) of each marker (NaN where no prediction exists).
pub fn continuity_flags(
    pts: &[Option<Vec3>],
    flags: &mut [bool],
    floor_mm: f64,
    k: f64,
    spacing_tol: f64,
    limit: usize,
) -> Vec<f64> {
    continuity_flags_with(pts, flags, floor_mm, k, spacing_tol, limit, &[])
}

/// [`continuity_flags`] where the markers marked in `suspect` (a measurement known to be less
/// reliable: found by the targeted search, partly hidden in a view) are held to half the
/// robust tolerance: such a centroid can be pulled along the epipolar line, which no stereo
/// test sees and only the arc through its neighbours does; a suspect that does not fit is
/// substituted (or its frame rejected) rather than kept as a wrong measurement.
pub fn continuity_flags_with(
    pts: &[Option<Vec3>],
    flags: &mut [bool],
    floor_mm: f64,
    k: f64,
    spacing_tol: f64,
    limit: usize,
    suspect: &[bool],
) -> Vec<f64> {
    let n = pts.len();
    let is_suspect = |i: usize| suspect.get(i).copied().unwrap_or(false);
    let mut resid = vec![f64::NAN; n];
    for _round in 0..=limit {
        if flags.iter().filter(|f| **f).count() > limit {
            break;
        }
        for i in 0..n {
            // Residuals scaled to the gain of an interior predictor (sqrt 2): one tolerance fits
            // interior markers and the noisier extrapolated ends.
            resid[i] = match (pts[i], predict_with_gain(pts, flags, i)) {
                (Some(p), Some((q, gain))) if !flags[i] => {
                    norm(&sub(&p, &q)) * std::f64::consts::SQRT_2 / gain
                }
                _ => f64::NAN,
            };
        }
        let Some(med) = residual_median(&resid) else {
            break;
        };
        let tol = continuity_tolerance(floor_mm, k, med);
        // Spacing between consecutive unflagged markers, per index step.
        let mut gaps: Vec<(usize, usize, f64)> = Vec::new();
        let mut prev: Option<usize> = None;
        for j in 0..n {
            if pts[j].is_some() && !flags[j] {
                if let Some(a) = prev {
                    gaps.push((
                        a,
                        j,
                        norm(&sub(&pts[j].unwrap(), &pts[a].unwrap())) / (j - a) as f64,
                    ));
                }
                prev = Some(j);
            }
        }
        let mut gv: Vec<f64> = gaps.iter().map(|g| g.2).collect();
        let med_gap = median(&mut gv).unwrap_or(0.0);
        let gap_bad = |a: usize, b: usize| {
            gaps.iter()
                .find(|g| g.0 == a && g.1 == b)
                .is_some_and(|g| (g.2 - med_gap).abs() > spacing_tol * med_gap)
        };
        let mut suspects: Vec<usize> = Vec::new();
        for i in 0..n {
            if flags[i] || pts[i].is_none() {
                continue;
            }
            let tol_i = if is_suspect(i) {
                continuity_tolerance(floor_mm, 0.5 * k, med)
            } else {
                tol
            };
            let score = if resid[i].is_finite() {
                resid[i] / tol_i
            } else {
                0.0
            };
            let nb: Vec<(usize, usize)> = gaps
                .iter()
                .filter(|g| g.0 == i || g.1 == i)
                .map(|g| (g.0, g.1))
                .collect();
            let spacing_broken =
                med_gap > 0.0 && !nb.is_empty() && nb.iter().all(|&(a, b)| gap_bad(a, b));
            if score > 1.0 || spacing_broken {
                suspects.push(i);
            }
        }
        // One bad marker also spoils its neighbours' predictions, so the largest residual need
        // not be the culprit: flag the suspect whose exclusion best explains the others
        // (smallest sum of squared residuals of the remaining markers).
        let mut worst: Option<(usize, f64)> = None;
        for &c in &suspects {
            let mut trial = flags.to_vec();
            trial[c] = true;
            let mut ss = 0.0;
            for j in 0..n {
                if trial[j] {
                    continue;
                }
                if let (Some(p), Some((q, gain))) = (pts[j], predict_with_gain(pts, &trial, j)) {
                    ss += (norm(&sub(&p, &q)) / gain).powi(2);
                }
            }
            if worst.is_none_or(|w| ss < w.1) {
                worst = Some((c, ss));
            }
        }
        match worst {
            Some((i, _)) => flags[i] = true,
            None => break,
        }
    }
    resid
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Markers on a planar arc of curvature `kappa` (1/mm), spacing `ds` mm, tilted in 3-D.
    fn arc_markers(n: usize, ds: f64, kappa: f64) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let s = i as f64 * ds;
                let (x, y) = if kappa.abs() < 1e-12 {
                    (0.0, s)
                } else {
                    ((1.0 - (kappa * s).cos()) / kappa, (kappa * s).sin() / kappa)
                };
                // Tilt the plane so that the test is not axis-aligned.
                [x + 10.0, 0.8 * y + 5.0, 300.0 + 0.6 * y]
            })
            .collect()
    }

    #[test]
    fn bend_plane_of_a_tilted_arc_ignores_an_off_plane_marker() {
        let mut m: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.04).into_iter().map(Some).collect();
        let want = [0.0, 0.6, -0.8];
        m[7] = Some(add(&m[7].unwrap(), &scale(&want, 2.0)));
        let pl = bend_plane(&m, &[false; 30]).unwrap();
        assert!(dot(&pl.normal, &want).abs() > 1.0 - 1e-9, "{:?}", pl.normal);
        assert!(pl.rms_mm < 1e-6 && pl.spread_mm > 1.0, "{pl:?}");
        // excluded markers do not count, and a straight chain defines no plane
        let mut ex = [false; 30];
        ex[3..30].iter_mut().for_each(|e| *e = true);
        assert!(bend_plane(&m, &ex).is_none());
        let line: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.0).into_iter().map(Some).collect();
        assert!(bend_plane(&line, &[false; 30]).unwrap().spread_mm < 1e-6);
    }

    #[test]
    fn a_marker_on_one_views_ray_takes_its_depth_from_the_bend_plane() {
        let m: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.04).into_iter().map(Some).collect();
        let pl = bend_plane(&m, &[false; 30]).unwrap();
        let truth = m[29].unwrap();
        let o = [40.0, -20.0, 0.0];
        let d = scale(&sub(&truth, &o), 1.0 / norm(&sub(&truth, &o)));
        let prior = add(&truth, &[0.3, -0.2, 0.4]);
        // plane and ray: exact whatever the prior
        let got = place_on_ray(o, d, &[(prior, 0.3)], Some(&pl));
        assert!(norm(&sub(&got, &truth)) < 0.01, "{got:?}");
        // no plane: the prior's foot on the ray, off by the prior's error along the ray only
        let foot = place_on_ray(o, d, &[(prior, 0.3)], None);
        let along = dot(&sub(&prior, &truth), &d).abs();
        assert!((norm(&sub(&foot, &truth)) - along).abs() < 1e-9);
        assert!(along < norm(&sub(&prior, &truth)));
        // a straight chain's plane is not used
        let line: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.0).into_iter().map(Some).collect();
        let lp = bend_plane(&line, &[false; 30]).unwrap();
        assert_eq!(place_on_ray(o, d, &[(prior, 0.3)], Some(&lp)), foot);
        // two priors: their depths along the ray averaged by inverse variance
        let far = add(&truth, &scale(&d, 1.0));
        let two = place_on_ray(o, d, &[(truth, 0.1), (far, 0.2)], None);
        assert!((dot(&sub(&two, &truth), &d) - 0.2).abs() < 1e-9, "{two:?}");
    }

    #[test]
    fn arc_through_three_points_recovers_a_circle_and_a_line() {
        for kappa in [0.0, 0.01, 0.045, -0.03] {
            let m = arc_markers(10, 1.2, kappa);
            for (idx, target) in [
                ([2usize, 3, 5], 4usize),
                ([1, 3, 4], 2),
                ([5, 6, 7], 8),
                ([3, 4, 5], 1),
            ] {
                let got = arc_point(idx.map(|v| v as f64), idx.map(|j| m[j]), target as f64);
                assert!(
                    norm(&sub(&got, &m[target])) < 1e-9,
                    "kappa {kappa} {idx:?}: {got:?} vs {:?}",
                    m[target]
                );
            }
        }
    }

    #[test]
    fn predict_interior_and_end_markers_on_an_arc() {
        let m: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.04).into_iter().map(Some).collect();
        let none = vec![false; 30];
        for i in [0, 1, 14, 28, 29] {
            let q = predict(&m, &none, i).unwrap();
            assert!(norm(&sub(&q, &m[i].unwrap())) < 1e-9, "{i}");
        }
        let mut holes = m.clone();
        holes[14] = None;
        assert!(norm(&sub(&predict(&holes, &none, 15).unwrap(), &m[15].unwrap())) < 1e-9);
    }

    #[test]
    fn a_suspect_marker_is_held_to_half_the_tolerance() {
        // Noisy markers (the tolerance, 6 robust sigmas, well above the floor) and one marker
        // 0.3 mm off: kept as an ordinary measurement, flagged as a suspect (searched) one.
        let mut m: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.03).into_iter().map(Some).collect();
        for (i, q) in m.iter_mut().enumerate() {
            let mut x = q.unwrap();
            x[2] += 0.12 * (((i as f64 * 12.9898).sin() * 43758.5453).fract() - 0.5);
            *q = Some(x);
        }
        let mut x = m[12].unwrap();
        x[2] += 0.3;
        m[12] = Some(x);
        let mut flags = vec![false; 30];
        let res = continuity_flags(&m, &mut flags, 0.15, 6.0, 0.35, 1);
        assert!(flags.iter().all(|f| !f), "{flags:?} {res:?}");
        let mut suspect = vec![false; 30];
        suspect[12] = true;
        let mut flags = vec![false; 30];
        continuity_flags_with(&m, &mut flags, 0.15, 6.0, 0.35, 1, &suspect);
        let got: Vec<usize> = (0..30).filter(|&i| flags[i]).collect();
        assert_eq!(got, vec![12]);
    }

    #[test]
    fn one_displaced_marker_is_flagged_and_nothing_else() {
        let clean: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.035).into_iter().map(Some).collect();
        for bad in [0usize, 7, 29] {
            let mut m = clean.clone();
            let mut p = m[bad].unwrap();
            p[2] += 0.8;
            m[bad] = Some(p);
            let mut flags = vec![false; 30];
            continuity_flags(&m, &mut flags, 0.15, 6.0, 0.35, 1);
            let got: Vec<usize> = (0..30).filter(|&i| flags[i]).collect();
            assert_eq!(got, vec![bad]);
        }
        let mut flags = vec![false; 30];
        continuity_flags(&clean, &mut flags, 0.15, 6.0, 0.35, 1);
        assert!(flags.iter().all(|f| !f));
    }

    #[test]
    fn two_swapped_markers_give_more_than_one_flag() {
        let mut m: Vec<Option<Vec3>> = arc_markers(30, 1.2, 0.02).into_iter().map(Some).collect();
        m.swap(10, 11);
        let mut flags = vec![false; 30];
        continuity_flags(&m, &mut flags, 0.15, 6.0, 0.35, 1);
        assert!(flags.iter().filter(|f| **f).count() > 1);
    }
}
