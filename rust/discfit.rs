//! Sub-pixel centres of marker discs by fitting a blurred-disc model to their chroma, with an
//! optional straight occluding edge: the centre of a marker that an instrument, an obstacle's
//! silhouette or a specular glint hides in part.
//!
//! Model of one marker's hue-gated chroma at pixel `(x, y)`:
//! `m = A * sig((R - |p - c|) / s) * sig((h - (p - c) . n) / s)`, with `sig` the logistic
//! function, `c` the centre, `A` the peak chroma, `R` the disc radius and `s` the blur (both
//! px, shared by all markers of an image, so measured on unoccluded ones), and the occluding
//! half-plane beyond the line at signed distance `h` from `c` along the unit normal
//! `n = (cos theta, sin theta)`. Without an occluder the last factor is 1. A centroid of a
//! partly hidden disc is pulled towards its visible part by up to half a radius; the fitted
//! centre is not, because the model explains the missing part.

// Small dense normal equations read clearer indexed than as iterator chains.
#![allow(clippy::needless_range_loop)]

use crate::numerics::solve;

/// One pixel sample: position (px, pixel centres at integers) and observed chroma.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    pub x: f64,
    pub y: f64,
    pub g: f64,
}

/// Radius and blur (px) of the markers' image discs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DiscShape {
    pub radius: f64,
    pub blur: f64,
}

/// A fitted centre and how well the model explains the samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DiscFit {
    pub u: f64,
    pub v: f64,
    /// Peak chroma `A`.
    pub peak: f64,
    /// Sum of squared residuals (chroma^2).
    pub cost: f64,
}

/// The occluded model is chosen only when it explains the pixels this much better than an
/// unoccluded disc of the same shape: on unoccluded markers the two costs are equal (the
/// half-plane moves out of the disc), on markers hidden by a third or more, or glared, the
/// ratio measured 0.1-0.6 on the simulator's frames.
pub const OCCLUSION_COST_RATIO: f64 = 0.7;

/// The cut disc must explain a blob's pixels this much better than a whole oblique marker (an
/// ellipse of the markers' radius). Closer to 1 than [`OCCLUSION_COST_RATIO`]: both models
/// have five parameters and the same major axis, and a marker at the tube's limb is explained
/// equally by both (cost ratios 0.91-1.36 on the blind renderer's validation draw 63), an
/// instrument's straight edge across one clearly better by the cut disc (0.3-0.82 in the
/// simulator's `hidden` frames).
pub const OBLIQUE_COST_RATIO: f64 = 0.9;

#[inline]
fn sig(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// Levenberg-Marquardt on `N` parameters. `resid(q)` and `eval(q)` prepare, once per parameter
/// vector, a function of one sample giving its residual (`resid`) or its residual and gradient
/// (`eval`). Stops when a step moves no parameter by more than 1e-5 or the cost by a relative
/// 1e-9, or after `max_iter` steps. Returns the parameters and the final cost, or `None` when
/// the normal equations are singular (too few samples).
fn levenberg_marquardt<const N: usize, R, E>(
    mut q: [f64; N],
    samples: &[Sample],
    resid: impl Fn(&[f64; N]) -> R,
    eval: impl Fn(&[f64; N]) -> E,
    max_iter: usize,
) -> Option<([f64; N], f64)>
where
    R: Fn(&Sample) -> f64,
    E: Fn(&Sample) -> (f64, [f64; N]),
{
    let cost_of = |q: &[f64; N]| {
        let f = resid(q);
        samples.iter().map(|s| f(s).powi(2)).sum::<f64>()
    };
    let mut cost = cost_of(&q);
    let mut lambda = 1e-3;
    for _ in 0..max_iter {
        let mut jtj = [[0.0f64; N]; N];
        let mut jtr = [0.0f64; N];
        let f = eval(&q);
        for s in samples {
            let (r, j) = f(s);
            for a in 0..N {
                jtr[a] += j[a] * r;
                for b in 0..=a {
                    jtj[a][b] += j[a] * j[b];
                }
            }
        }
        for a in 0..N {
            for b in 0..a {
                jtj[b][a] = jtj[a][b];
            }
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut m = jtj;
            for (a, row) in m.iter_mut().enumerate() {
                row[a] += lambda * jtj[a][a].max(1e-12);
            }
            let step = solve(m, jtr)?;
            let mut cand = q;
            for a in 0..N {
                cand[a] -= step[a];
            }
            let c = cost_of(&cand);
            if c.is_finite() && c < cost {
                let rel = (cost - c) / cost.max(1e-300);
                q = cand;
                cost = c;
                lambda = (lambda / 3.0).max(1e-9);
                improved = true;
                if rel < 1e-9 || step.iter().all(|d| d.abs() < 1e-5) {
                    return Some((q, cost));
                }
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    Some((q, cost))
}

/// The disc factor `sig((R - d) / s)` at a sample and its derivatives by the centre, `R` and
/// `s`: `(value, [d/dcx, d/dcy], d/dR, d/ds)`.
#[inline]
fn disc_factor(cx: f64, cy: f64, r: f64, s: f64, p: &Sample) -> (f64, [f64; 2], f64, f64) {
    let (dx, dy) = (p.x - cx, p.y - cy);
    let d = (dx * dx + dy * dy).sqrt().max(1e-9);
    let a = (r - d) / s;
    let sa = sig(a);
    let ds = sa * (1.0 - sa);
    (
        sa,
        [ds * dx / (d * s), ds * dy / (d * s)],
        ds / s,
        -ds * a / s,
    )
}

#[inline]
fn disc_value(cx: f64, cy: f64, r: f64, s: f64, p: &Sample) -> f64 {
    let (dx, dy) = (p.x - cx, p.y - cy);
    sig((r - (dx * dx + dy * dy).sqrt()) / s)
}

fn peak_of(samples: &[Sample]) -> f64 {
    samples.iter().map(|s| s.g).fold(0.0, f64::max)
}

/// Fit an unoccluded disc with free radius and blur, starting from centre `start`, radius
/// `radius0` and blur 0.6 px: the shape of the markers, measured on one that is fully visible.
pub fn fit_disc_shape(
    samples: &[Sample],
    start: [f64; 2],
    radius0: f64,
) -> Option<(DiscShape, DiscFit)> {
    let peak0 = peak_of(samples);
    if samples.len() < 8 || peak0 <= 0.0 || radius0 <= 0.0 {
        return None;
    }
    let resid = |q: &[f64; 5]| {
        let q = *q;
        move |p: &Sample| q[2] * disc_value(q[0], q[1], q[3], q[4].max(0.05), p) - p.g
    };
    let eval = |q: &[f64; 5]| {
        let q = *q;
        move |p: &Sample| {
            let (sa, dc, dr, dsb) = disc_factor(q[0], q[1], q[3], q[4].max(0.05), p);
            let a = q[2];
            (a * sa - p.g, [a * dc[0], a * dc[1], sa, a * dr, a * dsb])
        }
    };
    let q0 = [start[0], start[1], peak0, radius0, 0.6];
    let (q, cost) = levenberg_marquardt(q0, samples, resid, eval, 60)?;
    let ok = q[3] > 0.5 && q[3] < 3.0 * radius0 && q[4] > 0.05 && q[4] < q[3] && q[2] > 0.0;
    ok.then_some((
        DiscShape {
            radius: q[3],
            blur: q[4],
        },
        DiscFit {
            u: q[0],
            v: q[1],
            peak: q[2],
            cost,
        },
    ))
}

/// A whole ellipse marker (semi-axes `a`, `b` px, major axis at angle `th`, blur `s`) of unit
/// peak at sample `p`: its value, the sigmoid of the distance inside its boundary measured
/// along the ray from the centre (a disc of radius r when a = b = r), and that value's
/// gradient in `(cx, cy, a, b, th)`.
fn ellipse_factor(
    cx: f64,
    cy: f64,
    a: f64,
    b: f64,
    th: f64,
    s: f64,
    p: &Sample,
) -> (f64, [f64; 5]) {
    let (dx, dy) = (p.x - cx, p.y - cy);
    let d = (dx * dx + dy * dy).sqrt();
    let (ux, uy) = if d > 1e-9 {
        (dx / d, dy / d)
    } else {
        (1.0, 0.0)
    };
    let (ct, st) = (th.cos(), th.sin());
    let (c1, c2) = (ux * ct + uy * st, -ux * st + uy * ct);
    let q = (c1 / a).powi(2) + (c2 / b).powi(2);
    let e = 1.0 / q.sqrt();
    let e3 = e * e * e;
    let v = sig((e - d) / s);
    // d value / d (e - d)
    let k = v * (1.0 - v) / s;
    // the centre moves the ray's direction (through c1, c2) and the distance d
    let (de_dcx, de_dcy) = if d > 1e-9 {
        let (dux_x, duy_x) = ((ux * ux - 1.0) / d, ux * uy / d);
        let (dux_y, duy_y) = (ux * uy / d, (uy * uy - 1.0) / d);
        let dq = |dux: f64, duy: f64| {
            let (d1, d2) = (dux * ct + duy * st, -dux * st + duy * ct);
            2.0 * c1 * d1 / (a * a) + 2.0 * c2 * d2 / (b * b)
        };
        (-0.5 * e3 * dq(dux_x, duy_x), -0.5 * e3 * dq(dux_y, duy_y))
    } else {
        (0.0, 0.0)
    };
    (
        v,
        [
            k * (de_dcx + ux),
            k * (de_dcy + uy),
            k * e3 * c1 * c1 / (a * a * a),
            k * e3 * c2 * c2 / (b * b * b),
            -k * e3 * c1 * c2 * (1.0 / (a * a) - 1.0 / (b * b)),
        ],
    )
}

/// Fit a whole marker seen obliquely: an ellipse whose major semi-axis is the markers' radius
/// `radius` (tilting a disc away from the camera shortens only its minor axis), of the image's
/// blur: its cost, the alternative a partly hidden disc must beat. Five parameters: centre,
/// peak, minor semi-axis, angle. A free major axis would also fit the visible part of a disc
/// that an instrument does hide (the D shape a straight edge leaves).
fn fit_oblique_cost(samples: &[Sample], blur: f64, start: [f64; 2], radius: f64) -> Option<f64> {
    let peak0 = peak_of(samples);
    if samples.len() < 8 || peak0 <= 0.0 || radius <= 0.0 {
        return None;
    }
    let minor = |q: &[f64; 5]| q[3].clamp(0.3, radius);
    let resid = |q: &[f64; 5]| {
        let q = *q;
        move |p: &Sample| {
            let (v, _) = ellipse_factor(q[0], q[1], radius, minor(&q), q[4], blur, p);
            q[2] * v - p.g
        }
    };
    let eval = |q: &[f64; 5]| {
        let q = *q;
        move |p: &Sample| {
            let (v, g) = ellipse_factor(q[0], q[1], radius, minor(&q), q[4], blur, p);
            let a = q[2];
            (a * v - p.g, [a * g[0], a * g[1], v, a * g[3], a * g[4]])
        }
    };
    // The major axis from the bright pixels' second moments (a circle start has no angle).
    let bright: Vec<&Sample> = samples.iter().filter(|p| p.g > 0.5 * peak0).collect();
    let w: f64 = bright.iter().map(|p| p.g).sum();
    let mx = bright.iter().map(|p| p.g * p.x).sum::<f64>() / w;
    let my = bright.iter().map(|p| p.g * p.y).sum::<f64>() / w;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in &bright {
        let (dx, dy) = (p.x - mx, p.y - my);
        sxx += p.g * dx * dx;
        syy += p.g * dy * dy;
        sxy += p.g * dx * dy;
    }
    let th0 = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let q0 = [start[0], start[1], peak0, 0.7 * radius, th0];
    let (q, cost) = levenberg_marquardt(q0, samples, resid, eval, 40)?;
    (q[2] > 0.0).then_some(cost)
}

/// Fit a disc of known shape, unoccluded.
pub fn fit_disc(samples: &[Sample], shape: DiscShape, start: [f64; 2]) -> Option<DiscFit> {
    let peak0 = peak_of(samples);
    if samples.len() < 6 || peak0 <= 0.0 {
        return None;
    }
    let (r, s) = (shape.radius, shape.blur);
    let resid = |q: &[f64; 3]| {
        let q = *q;
        move |p: &Sample| q[2] * disc_value(q[0], q[1], r, s, p) - p.g
    };
    let eval = |q: &[f64; 3]| {
        let q = *q;
        move |p: &Sample| {
            let (sa, dc, _, _) = disc_factor(q[0], q[1], r, s, p);
            (q[2] * sa - p.g, [q[2] * dc[0], q[2] * dc[1], sa])
        }
    };
    let (q, cost) = levenberg_marquardt([start[0], start[1], peak0], samples, resid, eval, 40)?;
    (q[2] > 0.0).then_some(DiscFit {
        u: q[0],
        v: q[1],
        peak: q[2],
        cost,
    })
}

/// Fit a disc of known shape cut by a straight occluding edge, from eight starting directions
/// of the edge (the fit is not convex in the edge angle); the best fit, with the edge's
/// signed distance `h` from the centre (px).
pub fn fit_occluded_disc(
    samples: &[Sample],
    shape: DiscShape,
    start: [f64; 2],
) -> Option<(DiscFit, f64)> {
    let peak0 = peak_of(samples);
    if samples.len() < 8 || peak0 <= 0.0 {
        return None;
    }
    let (r, s) = (shape.radius, shape.blur);
    let resid = |q: &[f64; 5]| {
        let (q, nx, ny) = (*q, q[3].cos(), q[3].sin());
        move |p: &Sample| {
            let b = (q[4] - ((p.x - q[0]) * nx + (p.y - q[1]) * ny)) / s;
            q[2] * disc_value(q[0], q[1], r, s, p) * sig(b) - p.g
        }
    };
    let eval = |q: &[f64; 5]| {
        let (q, nx, ny) = (*q, q[3].cos(), q[3].sin());
        move |p: &Sample| {
            let (cx, cy, a, h) = (q[0], q[1], q[2], q[4]);
            let (sa, dc, _, _) = disc_factor(cx, cy, r, s, p);
            let (dx, dy) = (p.x - cx, p.y - cy);
            let sb = sig((h - (dx * nx + dy * ny)) / s);
            let db = sb * (1.0 - sb) / s;
            (
                a * sa * sb - p.g,
                [
                    a * (dc[0] * sb + sa * db * nx),
                    a * (dc[1] * sb + sa * db * ny),
                    sa * sb,
                    a * sa * db * (dx * ny - dy * nx),
                    a * sa * db,
                ],
            )
        }
    };
    // A few steps from each of eight edge directions, then the two best to convergence.
    let mut starts: Vec<([f64; 5], f64)> = (0..8)
        .filter_map(|k| {
            let th = k as f64 * std::f64::consts::FRAC_PI_4;
            // The centroid of a partly hidden disc lies on the visible side: start half a
            // pixel towards the edge.
            let q0 = [
                start[0] + 0.5 * th.cos(),
                start[1] + 0.5 * th.sin(),
                peak0,
                th,
                0.5 * r,
            ];
            levenberg_marquardt(q0, samples, resid, eval, 4)
        })
        .collect();
    starts.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut best: Option<([f64; 5], f64)> = None;
    for (q0, _) in starts.into_iter().take(2) {
        if let Some((q, c)) = levenberg_marquardt(q0, samples, resid, eval, 40) {
            if q[2] > 0.0 && best.is_none_or(|b| c < b.1) {
                best = Some((q, c));
            }
        }
    }
    let (q, cost) = best?;
    Some((
        DiscFit {
            u: q[0],
            v: q[1],
            peak: q[2],
            cost,
        },
        q[4],
    ))
}

/// Centre of a marker that may be partly hidden: the occluded fit when it explains the pixels
/// clearly better than an unoccluded disc and its edge actually crosses the disc, its centre
/// within a radius of `start`; otherwise `None` (keep the centroid).
pub fn occlusion_aware_centre(
    samples: &[Sample],
    shape: DiscShape,
    start: [f64; 2],
) -> Option<[f64; 2]> {
    // Only the pixels a disc around `start` can explain: the faint rims of neighbouring
    // markers (below membership, so still in the patch) would add the same unexplained
    // residual to both models and blunt the comparison. The centroid is at most a radius off,
    // so this window still holds the hidden side.
    let reach = shape.radius + 4.0 * shape.blur + 0.5;
    let near_start: Vec<Sample> = samples
        .iter()
        .copied()
        .filter(|p| (p.x - start[0]).hypot(p.y - start[1]) <= reach)
        .collect();
    let samples = &near_start[..];
    let plain = fit_disc(samples, shape, start)?;
    let (occ, h) = fit_occluded_disc(samples, shape, start)?;
    let r = shape.radius;
    let cuts = h > -0.5 * r && h < r;
    let near = (occ.u - start[0]).hypot(occ.v - start[1]) <= r;
    let beats = |cost: f64| occ.cost < OCCLUSION_COST_RATIO * cost;
    if !(cuts && near && beats(plain.cost)) {
        return None;
    }
    // A whole marker that only looks smaller than the image's median must not be taken for a
    // cut one: a disc of its own size and blur (at the tube's limb, under a dim rim) or an
    // ellipse (a painted disc seen obliquely) explains it as well. Fitted only here, where the
    // occluded fit would otherwise be taken (rare), because the ellipse fit is the costly one.
    let own = fit_disc_shape(samples, start, r).map_or(f64::INFINITY, |(_, f)| f.cost);
    if !beats(own) {
        return None;
    }
    let oblique = fit_oblique_cost(samples, shape.blur, start, r).unwrap_or(f64::INFINITY);
    (occ.cost < OBLIQUE_COST_RATIO * oblique).then_some([occ.u, occ.v])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples of `model(dx, dy)` (chroma, offsets from the centre `c` in px) over a 15x15
    /// patch, with a deterministic +-2 chroma ripple as noise.
    fn render_model(c: [f64; 2], model: impl Fn(f64, f64) -> f64) -> Vec<Sample> {
        let mut out = Vec::new();
        for y in -7..=7 {
            for x in -7..=7 {
                let (xf, yf) = (c[0].round() + x as f64, c[1].round() + y as f64);
                let ripple = 2.0 * ((x * 7 + y * 13) as f64).sin();
                out.push(Sample {
                    x: xf,
                    y: yf,
                    g: (model(xf - c[0], yf - c[1]) + ripple).max(0.0),
                });
            }
        }
        out
    }

    /// A disc of `shape`, optionally cut by the edge `(angle, offset h px)`.
    fn render(c: [f64; 2], shape: DiscShape, edge: Option<(f64, f64)>) -> Vec<Sample> {
        render_model(c, |dx, dy| {
            let mut m = 150.0 * sig((shape.radius - dx.hypot(dy)) / shape.blur);
            if let Some((th, h)) = edge {
                m *= sig((h - (dx * th.cos() + dy * th.sin())) / shape.blur);
            }
            m
        })
    }

    const SHAPE: DiscShape = DiscShape {
        radius: 3.1,
        blur: 0.6,
    };

    fn centroid(s: &[Sample]) -> [f64; 2] {
        let w: f64 = s.iter().map(|p| p.g).sum();
        [
            s.iter().map(|p| p.g * p.x).sum::<f64>() / w,
            s.iter().map(|p| p.g * p.y).sum::<f64>() / w,
        ]
    }

    #[test]
    fn the_shape_of_a_visible_disc_is_measured() {
        let c = [20.3, 11.7];
        let s = render(c, SHAPE, None);
        let (shape, fit) = fit_disc_shape(&s, centroid(&s), 2.5).unwrap();
        assert!((shape.radius - 3.1).abs() < 0.05, "{shape:?}");
        assert!((shape.blur - 0.6).abs() < 0.05, "{shape:?}");
        assert!(
            (fit.u - c[0]).abs() < 0.05 && (fit.v - c[1]).abs() < 0.05,
            "{fit:?}"
        );
    }

    #[test]
    fn a_disc_hidden_by_a_third_gets_its_true_centre_back() {
        let c = [40.6, 22.2];
        // a third hidden (h 0.8 px), half (0), a sliver (1.5): none is taken for a whole
        // smaller or oblique marker
        for (k, h) in (0..6).flat_map(|k| [(k, 0.8), (k, 0.0), (k, 1.5)]) {
            let th = 0.4 + k as f64;
            let s = render(c, SHAPE, Some((th, h)));
            let start = centroid(&s);
            // The centroid sits on the visible side, off the true centre.
            assert!((start[0] - c[0]).hypot(start[1] - c[1]) > 0.2, "{start:?}");
            let got = occlusion_aware_centre(&s, SHAPE, start).unwrap();
            let e = (got[0] - c[0]).hypot(got[1] - c[1]);
            assert!(e < 0.05, "edge {th}, h {h}: centre off by {e} px");
        }
    }

    #[test]
    fn a_visible_disc_is_left_to_its_centroid() {
        let s = render([12.4, 9.9], SHAPE, None);
        assert_eq!(occlusion_aware_centre(&s, SHAPE, centroid(&s)), None);
    }

    #[test]
    fn a_whole_marker_smaller_than_the_median_is_left_to_its_centroid() {
        // Markers at the tube's limb or under a dim rim look smaller than the image's median
        // marker (SHAPE): a whole disc of their own size explains them, no edge hides a part.
        for (k, radius) in [2.0, 2.3, 2.6].into_iter().enumerate() {
            let small = DiscShape { radius, blur: 0.6 };
            let s = render([20.3 + 0.1 * k as f64, 14.6], small, None);
            assert_eq!(
                occlusion_aware_centre(&s, SHAPE, centroid(&s)),
                None,
                "a whole disc of radius {radius} px was taken for a hidden one"
            );
        }
    }

    /// An ellipse marker (a disc seen obliquely): semi-axes `a`, `b` px, major axis at `th`.
    fn render_ellipse(c: [f64; 2], a: f64, b: f64, th: f64) -> Vec<Sample> {
        render_model(c, |dx, dy| {
            let (p, q) = (
                dx * th.cos() + dy * th.sin(),
                -dx * th.sin() + dy * th.cos(),
            );
            // the radial distance to the boundary, as the model measures it
            let d = p.hypot(q);
            let edge = if d > 1e-9 {
                d / ((p / a).powi(2) + (q / b).powi(2)).sqrt()
            } else {
                a
            };
            150.0 * sig((edge - d) / SHAPE.blur)
        })
    }

    #[test]
    fn an_oblique_whole_marker_is_left_to_its_centroid() {
        // A painted disc near the tube's limb is seen as an ellipse: not a disc cut by an edge.
        for (k, (a, b)) in [(3.1, 1.9), (3.1, 2.4), (3.1, 1.4)].into_iter().enumerate() {
            let s = render_ellipse([20.3, 14.6 + 0.2 * k as f64], a, b, 0.3 + k as f64);
            assert_eq!(
                occlusion_aware_centre(&s, SHAPE, centroid(&s)),
                None,
                "an ellipse of semi-axes {a} x {b} px was taken for a hidden disc"
            );
        }
    }

    #[test]
    fn the_ellipse_gradient_matches_central_differences() {
        let q = [10.2, 7.7, 3.1, 1.8, 0.7];
        for (x, y) in [(12.0, 8.0), (9.0, 5.0), (10.0, 10.0), (14.0, 7.0)] {
            let p = Sample { x, y, g: 0.0 };
            let (_, g) = ellipse_factor(q[0], q[1], q[2], q[3], q[4], 0.6, &p);
            for i in 0..5 {
                let (mut hi, mut lo) = (q, q);
                hi[i] += 1e-6;
                lo[i] -= 1e-6;
                let f = |q: [f64; 5]| ellipse_factor(q[0], q[1], q[2], q[3], q[4], 0.6, &p).0;
                let num = (f(hi) - f(lo)) / 2e-6;
                assert!(
                    (g[i] - num).abs() < 1e-6,
                    "({x}, {y}) d/dq{i}: {} vs {num}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn too_few_samples_give_no_fit() {
        let s = &render([5.0, 5.0], SHAPE, None)[..4];
        assert!(fit_disc_shape(s, [5.0, 5.0], 3.0).is_none());
        assert!(occlusion_aware_centre(s, SHAPE, [5.0, 5.0]).is_none());
    }
}
