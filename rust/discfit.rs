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
    (occ.cost < OCCLUSION_COST_RATIO * plain.cost && cuts && near).then_some([occ.u, occ.v])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples of the model over a patch, with a deterministic +-2 chroma ripple as noise.
    fn render(c: [f64; 2], shape: DiscShape, edge: Option<(f64, f64)>) -> Vec<Sample> {
        let mut out = Vec::new();
        for y in -7..=7 {
            for x in -7..=7 {
                let (xf, yf) = (c[0].round() + x as f64, c[1].round() + y as f64);
                let (dx, dy) = (xf - c[0], yf - c[1]);
                let mut m = 150.0 * sig((shape.radius - dx.hypot(dy)) / shape.blur);
                if let Some((th, h)) = edge {
                    m *= sig((h - (dx * th.cos() + dy * th.sin())) / shape.blur);
                }
                let ripple = 2.0 * ((x * 7 + y * 13) as f64).sin();
                out.push(Sample {
                    x: xf,
                    y: yf,
                    g: (m + ripple).max(0.0),
                });
            }
        }
        out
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
        for k in 0..6 {
            let th = 0.4 + k as f64;
            let s = render(c, SHAPE, Some((th, 0.8)));
            let start = centroid(&s);
            // The centroid sits on the visible side, far off.
            assert!((start[0] - c[0]).hypot(start[1] - c[1]) > 0.4, "{start:?}");
            let got = occlusion_aware_centre(&s, SHAPE, start).unwrap();
            let e = (got[0] - c[0]).hypot(got[1] - c[1]);
            assert!(e < 0.05, "edge {th}: centre off by {e} px");
        }
    }

    #[test]
    fn a_visible_disc_is_left_to_its_centroid() {
        let s = render([12.4, 9.9], SHAPE, None);
        assert_eq!(occlusion_aware_centre(&s, SHAPE, centroid(&s)), None);
    }

    #[test]
    fn too_few_samples_give_no_fit() {
        let s = &render([5.0, 5.0], SHAPE, None)[..4];
        assert!(fit_disc_shape(s, [5.0, 5.0], 3.0).is_none());
        assert!(occlusion_aware_centre(s, SHAPE, [5.0, 5.0]).is_none());
    }
}
