//! Stereo geometry: the full OpenCV lens model (k1..k6 rational radial, p1 p2 tangential, s1..s4
//! thin prism), its iterative inversion as in `cv::undistortPoints`, the epipolar constraint,
//! linear (DLT) triangulation and its Gauss-Newton refinement on the reprojection error.
//!
//! Conventions: pixels are in the original (distorted) images; normalised coordinates are
//! `(X/Z, Y/Z)` in a camera's frame; 3-D points are mm in the left camera frame and
//! `X_right = R X_left + T`.

use crate::error::{Error, Result};
use crate::numerics::{add, matmul, matvec, norm, solve3, transpose};
pub use crate::numerics::{Mat3, Vec3};

/// One camera's intrinsics (OpenCV: skew is not part of the model).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 (OpenCV order; missing trailing terms are zero).
    pub dist: [f64; 12],
}

impl Camera {
    /// From a 3x3 camera matrix (row-major) and 4, 5, 8, 12 or 14 OpenCV coefficients
    /// (14 only with zero tilt tau_x, tau_y: the tilted model is not supported).
    pub fn new(k: &Mat3, d: &[f64]) -> Result<Self> {
        if !matches!(d.len(), 4 | 5 | 8 | 12 | 14) {
            return Err(Error::InvalidArgument(format!(
                "distortion must hold 4, 5, 8, 12 or 14 coefficients, got {}",
                d.len()
            )));
        }
        if d.len() == 14 && (d[12] != 0.0 || d[13] != 0.0) {
            return Err(Error::InvalidArgument(
                "tilted sensor model (tau_x, tau_y != 0) is not supported".into(),
            ));
        }
        if !(k[0][0] > 0.0 && k[1][1] > 0.0)
            || k.iter().flatten().any(|v| !v.is_finite())
            || d.iter().any(|v| !v.is_finite())
        {
            return Err(Error::InvalidArgument(
                "camera matrix needs finite values and fx, fy > 0".into(),
            ));
        }
        let mut dist = [0.0; 12];
        for (o, v) in dist.iter_mut().zip(d.iter()) {
            *o = *v;
        }
        Ok(Self {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
            dist,
        })
    }

    /// Apply the lens model to normalised coordinates (OpenCV `projectPoints` without K).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let k = &self.dist;
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let radial =
            (1.0 + k[0] * r2 + k[1] * r4 + k[4] * r6) / (1.0 + k[5] * r2 + k[6] * r4 + k[7] * r6);
        let xd =
            x * radial + 2.0 * k[2] * x * y + k[3] * (r2 + 2.0 * x * x) + k[8] * r2 + k[9] * r4;
        let yd =
            y * radial + k[2] * (r2 + 2.0 * y * y) + 2.0 * k[3] * x * y + k[10] * r2 + k[11] * r4;
        (xd, yd)
    }

    /// Normalised coordinates -> distorted pixels.
    pub fn to_pixel(&self, x: f64, y: f64) -> [f64; 2] {
        let (xd, yd) = self.distort(x, y);
        [self.fx * xd + self.cx, self.fy * yd + self.cy]
    }

    /// Distorted pixels -> normalised coordinates, by the fixed-point iteration of OpenCV's
    /// `cvUndistortPointsInternal`: x <- (x0 - tangential(x)) / radial(x). `iters` caps the
    /// iterations (OpenCV's default is 5); it stops early once the update is below 1e-15.
    pub fn undistort(&self, u: f64, v: f64, iters: usize) -> [f64; 2] {
        let k = &self.dist;
        let x0 = (u - self.cx) / self.fx;
        let y0 = (v - self.cy) / self.fy;
        let (mut x, mut y) = (x0, y0);
        for _ in 0..iters {
            let r2 = x * x + y * y;
            let icdist = (1.0 + ((k[7] * r2 + k[6]) * r2 + k[5]) * r2)
                / (1.0 + ((k[4] * r2 + k[1]) * r2 + k[0]) * r2);
            if icdist < 0.0 {
                // OpenCV's guard: outside the lens model's monotonic range, keep the input.
                return [x0, y0];
            }
            let dx = 2.0 * k[2] * x * y + k[3] * (r2 + 2.0 * x * x) + k[8] * r2 + k[9] * r2 * r2;
            let dy = k[2] * (r2 + 2.0 * y * y) + 2.0 * k[3] * x * y + k[10] * r2 + k[11] * r2 * r2;
            let nx = (x0 - dx) * icdist;
            let ny = (y0 - dy) * icdist;
            let done = (nx - x).abs() + (ny - y).abs() < 1e-15;
            x = nx;
            y = ny;
            if done {
                break;
            }
        }
        [x, y]
    }
}

/// The calibrated pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoRig {
    pub left: Camera,
    pub right: Camera,
    pub r: Mat3,
    /// mm.
    pub t: Vec3,
    /// Image size the calibration belongs to, px.
    pub width: usize,
    pub height: usize,
}

impl StereoRig {
    /// Validate and assemble.
    pub fn new(
        left: Camera,
        right: Camera,
        r: Mat3,
        t: Vec3,
        width: usize,
        height: usize,
    ) -> Result<Self> {
        if r.iter().flatten().chain(t.iter()).any(|v| !v.is_finite()) {
            return Err(Error::InvalidArgument("R and T must be finite".into()));
        }
        let rtr = matmul(&transpose(&r), &r);
        let off: f64 = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .map(|(i, j)| (rtr[i][j] - (i == j) as u8 as f64).abs())
            .sum();
        if off > 1e-6 {
            return Err(Error::InvalidArgument(format!(
                "R is not a rotation (|R^T R - I| = {off:.2e})"
            )));
        }
        if norm(&t) <= 0.0 || width == 0 || height == 0 {
            return Err(Error::InvalidArgument(
                "T must be non-zero and the image size positive".into(),
            ));
        }
        Ok(Self {
            left,
            right,
            r,
            t,
            width,
            height,
        })
    }

    /// 3x4 projection matrices in normalised coordinates: `[I | 0]` and `[R | T]`.
    pub fn projections(&self) -> ([[f64; 4]; 3], [[f64; 4]; 3]) {
        let mut p1 = [[0.0; 4]; 3];
        let mut p2 = [[0.0; 4]; 3];
        for i in 0..3 {
            p1[i][i] = 1.0;
            p2[i][..3].copy_from_slice(&self.r[i]);
            p2[i][3] = self.t[i];
        }
        (p1, p2)
    }

    /// Essential matrix `E = [T]x R`, `x_r^T E x_l = 0` for normalised points.
    pub fn essential(&self) -> Mat3 {
        let t = self.t;
        let tx = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]];
        matmul(&tx, &self.r)
    }

    /// Distance of the right point from the epipolar line of the left point, right-image px
    /// (normalised distance times the right camera's mean focal length).
    pub fn epipolar_distance_px(&self, e: &Mat3, xl: [f64; 2], xr: [f64; 2]) -> f64 {
        let l = matvec(e, &[xl[0], xl[1], 1.0]);
        let num = (xr[0] * l[0] + xr[1] * l[1] + l[2]).abs();
        let den = (l[0] * l[0] + l[1] * l[1]).sqrt().max(1e-300);
        num / den * (self.right.fx * self.right.fy).sqrt()
    }

    /// Project a left-frame point into both original images, px.
    pub fn project(&self, x: &Vec3) -> ([f64; 2], [f64; 2]) {
        let xr = add(&matvec(&self.r, x), &self.t);
        (
            self.left.to_pixel(x[0] / x[2], x[1] / x[2]),
            self.right.to_pixel(xr[0] / xr[2], xr[1] / xr[2]),
        )
    }

    /// The viewing ray of a normalised point of one view (`right` = the right camera) in the
    /// left camera frame: its origin (that camera's centre, mm) and unit direction.
    pub fn ray(&self, right: bool, x: [f64; 2]) -> (Vec3, Vec3) {
        let d = [x[0], x[1], 1.0];
        let (o, d) = if right {
            let rt = transpose(&self.r);
            let o = matvec(&rt, &self.t);
            ([-o[0], -o[1], -o[2]], matvec(&rt, &d))
        } else {
            ([0.0; 3], d)
        };
        let l = norm(&d);
        (o, [d[0] / l, d[1] / l, d[2] / l])
    }

    /// RMS over the two views of the reprojection error of `x` against the measured pixels.
    pub fn reprojection_rms(&self, x: &Vec3, ul: [f64; 2], ur: [f64; 2]) -> f64 {
        let (pl, pr) = self.project(x);
        let el = (pl[0] - ul[0]).powi(2) + (pl[1] - ul[1]).powi(2);
        let er = (pr[0] - ur[0]).powi(2) + (pr[1] - ur[1]).powi(2);
        (0.5 * (el + er)).sqrt()
    }

    /// Triangulate from normalised coordinates: DLT, then optionally Gauss-Newton.
    pub fn triangulate(&self, xl: [f64; 2], xr: [f64; 2], refine: bool) -> Option<Vec3> {
        let (p1, p2) = self.projections();
        let x = triangulate_dlt(&p1, &p2, xl, xr)?;
        if refine {
            Some(self.refine(x, xl, xr))
        } else {
            Some(x)
        }
    }

    /// Gauss-Newton on the sum of squared reprojection errors in undistorted pixels of both
    /// views (Hartley & Zisserman, Multiple View Geometry, sec. 12.1: the DLT minimises an
    /// algebraic error; this moves the point to the geometric optimum).
    pub fn refine(&self, mut x: Vec3, xl: [f64; 2], xr: [f64; 2]) -> Vec3 {
        let ident: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let views = [
            (ident, [0.0; 3], xl, &self.left),
            (self.r, self.t, xr, &self.right),
        ];
        for _ in 0..10 {
            let mut jtj = [[0.0; 3]; 3];
            let mut jtr = [0.0; 3];
            for (r, t, meas, cam) in &views {
                let c = add(&matvec(r, &x), t);
                if c[2] <= 0.0 {
                    return x;
                }
                let iz = 1.0 / c[2];
                let res = [
                    cam.fx * (c[0] * iz - meas[0]),
                    cam.fy * (c[1] * iz - meas[1]),
                ];
                // d(projection)/d(camera point), then chain through R.
                let dp = [
                    [cam.fx * iz, 0.0, -cam.fx * c[0] * iz * iz],
                    [0.0, cam.fy * iz, -cam.fy * c[1] * iz * iz],
                ];
                let mut jrow = [[0.0; 3]; 2];
                for a in 0..2 {
                    for j in 0..3 {
                        jrow[a][j] = (0..3).map(|k| dp[a][k] * r[k][j]).sum();
                    }
                }
                for a in 0..2 {
                    for i in 0..3 {
                        jtr[i] += jrow[a][i] * res[a];
                        for j in 0..3 {
                            jtj[i][j] += jrow[a][i] * jrow[a][j];
                        }
                    }
                }
            }
            let Some(dx) = solve3(&jtj, &jtr) else {
                return x;
            };
            x = [x[0] - dx[0], x[1] - dx[1], x[2] - dx[2]];
            if norm(&dx) < 1e-12 {
                break;
            }
        }
        x
    }
}

/// Linear triangulation exactly as OpenCV's `triangulatePoints` builds it: rows
/// `x P3 - P1`, `y P3 - P2` of both views, solution = right singular vector of the smallest
/// singular value (Hartley & Zisserman sec. 12.2). The SVD is a one-sided Jacobi (Hestenes)
/// on the 4x4 system, which works on A itself rather than A^T A (that would square its
/// condition number). `None` for a point at infinity.
pub fn triangulate_dlt(
    p1: &[[f64; 4]; 3],
    p2: &[[f64; 4]; 3],
    x1: [f64; 2],
    x2: [f64; 2],
) -> Option<Vec3> {
    let mut a = [[0.0; 4]; 4];
    for (v, (p, x)) in [(p1, x1), (p2, x2)].iter().enumerate() {
        for k in 0..4 {
            a[2 * v][k] = x[0] * p[2][k] - p[0][k];
            a[2 * v + 1][k] = x[1] * p[2][k] - p[1][k];
        }
    }
    let h = null_vector4(a);
    if h[3].abs() < 1e-300 || !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some([h[0] / h[3], h[1] / h[3], h[2] / h[3]])
}

/// Undistort pixels (N) to normalised coordinates (N) with `cam`'s full lens model
/// (`Camera::undistort`, at least one iteration).
pub fn undistort_points(cam: &Camera, pts: &[[f64; 2]], iters: usize) -> Vec<[f64; 2]> {
    pts.iter()
        .map(|p| cam.undistort(p[0], p[1], iters.max(1)))
        .collect()
}

/// Project left-frame points (N) mm into the image of a camera with pose `X_cam = R X + T`
/// (T mm) and lens `cam`: (N) distorted px. A point on the camera plane (Z = 0) gives
/// non-finite pixels, as `cv2.projectPoints` does.
pub fn project_points(cam: &Camera, r: &Mat3, t: &Vec3, pts: &[Vec3]) -> Vec<[f64; 2]> {
    pts.iter()
        .map(|x| {
            let c = add(&matvec(r, x), t);
            cam.to_pixel(c[0] / c[2], c[1] / c[2])
        })
        .collect()
}

/// `triangulate_dlt` over matched pixel lists `x1`, `x2` (same length N): (N) points, NaN for
/// a point at infinity (as `cv2.triangulatePoints` followed by the homogeneous division).
pub fn triangulate_dlt_points(
    p1: &[[f64; 4]; 3],
    p2: &[[f64; 4]; 3],
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
) -> Vec<Vec3> {
    x1.iter()
        .zip(x2)
        .map(|(a, b)| triangulate_dlt(p1, p2, *a, *b).unwrap_or([f64::NAN; 3]))
        .collect()
}

fn null_vector4(mut u: [[f64; 4]; 4]) -> [f64; 4] {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..60 {
        let mut rotated = false;
        for p in 0..3 {
            for q in p + 1..4 {
                let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
                for row in &u {
                    alpha += row[p] * row[p];
                    beta += row[q] * row[q];
                    gamma += row[p] * row[q];
                }
                if gamma.abs() <= 1e-15 * (alpha * beta).sqrt() || gamma == 0.0 {
                    continue;
                }
                rotated = true;
                let zeta = (beta - alpha) / (2.0 * gamma);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let t = if zeta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = c * t;
                for m in [&mut u, &mut v] {
                    for row in m.iter_mut() {
                        let (a, b) = (row[p], row[q]);
                        row[p] = c * a - s * b;
                        row[q] = s * a + c * b;
                    }
                }
            }
        }
        if !rotated {
            break;
        }
    }
    let norms: Vec<f64> = (0..4)
        .map(|j| u.iter().map(|r| r[j] * r[j]).sum::<f64>())
        .collect();
    let jmin = (0..4)
        .min_by(|&a, &b| norms[a].total_cmp(&norms[b]))
        .unwrap();
    [v[0][jmin], v[1][jmin], v[2][jmin], v[3][jmin]]
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::numerics::sub;

    pub fn rot_y(a: f64) -> Mat3 {
        let (s, c) = a.sin_cos();
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    }

    pub fn test_rig() -> StereoRig {
        let k1 = [[2300.0, 0.0, 515.0], [0.0, 2302.0, 380.0], [0.0, 0.0, 1.0]];
        let k2 = [[2280.0, 0.0, 507.0], [0.0, 2281.0, 390.0], [0.0, 0.0, 1.0]];
        let left = Camera::new(&k1, &[-0.12, 0.15, 1e-4, -2e-4, 0.0]).unwrap();
        let right =
            Camera::new(&k2, &[-0.10, 0.08, -1e-4, 1e-4, 0.01, 0.001, 0.002, 0.003]).unwrap();
        let r = rot_y(0.28);
        let t = [-85.0, 0.5, 12.0];
        StereoRig::new(left, right, r, t, 1024, 768).unwrap()
    }

    #[test]
    fn each_views_ray_passes_through_the_point_it_sees() {
        let rig = test_rig();
        let x = [12.0, -7.5, 295.0];
        let (pl, pr) = rig.project(&x);
        for (right, px, cam) in [(false, pl, rig.left), (true, pr, rig.right)] {
            let (o, d) = rig.ray(right, cam.undistort(px[0], px[1], 50));
            let s = crate::numerics::dot(&sub(&x, &o), &d);
            let foot = crate::numerics::add(&o, &crate::numerics::scale(&d, s));
            assert!(norm(&sub(&foot, &x)) < 1e-9, "right = {right}: {foot:?}");
            assert!((norm(&d) - 1.0).abs() < 1e-12 && s > 0.0);
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        let rig = test_rig();
        for cam in [rig.left, rig.right] {
            for &(x, y) in &[(0.0, 0.0), (0.2, -0.15), (-0.22, 0.17), (0.05, 0.1)] {
                let px = cam.to_pixel(x, y);
                let back = cam.undistort(px[0], px[1], 50);
                assert!(
                    (back[0] - x).abs() < 1e-12 && (back[1] - y).abs() < 1e-12,
                    "{back:?} vs {x},{y}"
                );
            }
        }
    }

    #[test]
    fn triangulation_recovers_exact_points_and_refinement_keeps_them() {
        let rig = test_rig();
        for x in [
            [0.0, 0.0, 300.0],
            [12.0, -20.0, 290.0],
            [-30.0, 15.0, 310.0],
        ] {
            let (pl, pr) = rig.project(&x);
            let xl = rig.left.undistort(pl[0], pl[1], 50);
            let xr = rig.right.undistort(pr[0], pr[1], 50);
            for refine in [false, true] {
                let got = rig.triangulate(xl, xr, refine).unwrap();
                assert!(norm(&sub(&got, &x)) < 1e-8, "{got:?} vs {x:?}");
            }
            assert!(rig.reprojection_rms(&x, pl, pr) < 1e-9);
            assert!(rig.epipolar_distance_px(&rig.essential(), xl, xr) < 1e-8);
        }
    }

    #[test]
    fn refinement_lowers_the_reprojection_error_of_noisy_points() {
        let rig = test_rig();
        let x = [5.0, 3.0, 300.0];
        let (pl, pr) = rig.project(&x);
        let (pl, pr) = ([pl[0] + 0.4, pl[1] - 0.3], [pr[0] - 0.5, pr[1] + 0.6]);
        let xl = rig.left.undistort(pl[0], pl[1], 50);
        let xr = rig.right.undistort(pr[0], pr[1], 50);
        let lin = rig.triangulate(xl, xr, false).unwrap();
        let gn = rig.triangulate(xl, xr, true).unwrap();
        assert!(rig.reprojection_rms(&gn, pl, pr) < rig.reprojection_rms(&lin, pl, pr));
        // A vertical offset breaks the epipolar constraint by about its size.
        let d = rig.epipolar_distance_px(&rig.essential(), xl, xr);
        assert!(d > 0.5 && d < 1.5, "{d}");
    }

    #[test]
    fn bad_cameras_are_rejected() {
        let k = [[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]];
        assert!(Camera::new(&k, &[0.0; 5]).is_err());
        let k = [[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]];
        assert!(Camera::new(&k, &[0.0; 6]).is_err());
        let mut d = [0.0; 14];
        d[13] = 0.1;
        assert!(Camera::new(&k, &d).is_err());
        let c = Camera::new(&k, &[0.0; 4]).unwrap();
        assert!(StereoRig::new(
            c,
            c,
            [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [1.0, 0.0, 0.0],
            10,
            10
        )
        .is_err());
    }

    #[test]
    fn batch_projection_undistortion_and_triangulation_round_trip() {
        let rig = test_rig();
        let pts = [
            [0.0, 0.0, 300.0],
            [12.0, -20.0, 290.0],
            [-30.0, 15.0, 310.0],
        ];
        let ident = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let pl = project_points(&rig.left, &ident, &[0.0; 3], &pts);
        let pr = project_points(&rig.right, &rig.r, &rig.t, &pts);
        for (k, x) in pts.iter().enumerate() {
            let (el, er) = rig.project(x);
            assert_eq!((pl[k], pr[k]), (el, er));
        }
        let nl = undistort_points(&rig.left, &pl, 50);
        for (n, x) in nl.iter().zip(&pts) {
            assert!((n[0] - x[0] / x[2]).abs() < 1e-12 && (n[1] - x[1] / x[2]).abs() < 1e-12);
        }
        let nr = undistort_points(&rig.right, &pr, 50);
        let (p1, p2) = rig.projections();
        let got = triangulate_dlt_points(&p1, &p2, &nl, &nr);
        for (g, x) in got.iter().zip(&pts) {
            assert!(norm(&sub(g, x)) < 1e-8, "{g:?} vs {x:?}");
        }
        // A point on the camera plane projects to non-finite pixels instead of panicking.
        let bad = project_points(&rig.left, &ident, &[0.0; 3], &[[1.0, 1.0, 0.0]]);
        assert!(!bad[0][0].is_finite());
    }
}
