//! Parameters of the ground-truth engine, with the defaults documented in one place.
//!
//! The Python `gtkit.extract.ExtractParams` mirrors these field by field (a test checks that the
//! defaults agree); values cross the binding as a `name -> float` map so that every parameter can
//! be overridden from a TOML/YAML file without touching the binding.

use crate::error::{Error, Result};

/// A parameter value that travels as `f64` across the binding.
pub trait ParamValue: Sized {
    fn to_f64(&self) -> f64;
    fn from_f64(name: &str, v: f64) -> Result<Self>;
}

impl ParamValue for f64 {
    fn to_f64(&self) -> f64 {
        *self
    }
    fn from_f64(name: &str, v: f64) -> Result<Self> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(Error::InvalidArgument(format!(
                "parameter {name}: not a finite number ({v})"
            )))
        }
    }
}

impl ParamValue for usize {
    fn to_f64(&self) -> f64 {
        *self as f64
    }
    fn from_f64(name: &str, v: f64) -> Result<Self> {
        if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 1e9 {
            Ok(v as usize)
        } else {
            Err(Error::InvalidArgument(format!(
                "parameter {name}: expected a non-negative integer, got {v}"
            )))
        }
    }
}

impl ParamValue for bool {
    fn to_f64(&self) -> f64 {
        if *self {
            1.0
        } else {
            0.0
        }
    }
    fn from_f64(name: &str, v: f64) -> Result<Self> {
        if v == 0.0 || v == 1.0 {
            Ok(v == 1.0)
        } else {
            Err(Error::InvalidArgument(format!(
                "parameter {name}: expected a boolean, got {v}"
            )))
        }
    }
}

macro_rules! define_params {
    ($( $(#[doc = $doc:expr])* $name:ident : $ty:ty = $default:expr ),* $(,)?) => {
        /// Every tunable of segmentation, chaining, stereo and outlier handling.
        #[derive(Clone, Debug, PartialEq)]
        pub struct Params { $( $(#[doc = $doc])* pub $name: $ty, )* }

        impl Default for Params {
            fn default() -> Self { Self { $( $name: $default, )* } }
        }

        impl Params {
            /// Parameter names, in declaration order.
            pub const NAMES: &'static [&'static str] = &[$( stringify!($name) ),*];

            /// Value of a parameter by name, as `f64` (booleans as 0/1).
            pub fn get(&self, name: &str) -> Option<f64> {
                match name { $( stringify!($name) => Some(self.$name.to_f64()), )* _ => None }
            }

            /// Set one parameter by name (no validation of the whole set: call [`Params::validate`]).
            pub fn set(&mut self, name: &str, value: f64) -> Result<()> {
                match name {
                    $( stringify!($name) => { self.$name = <$ty as ParamValue>::from_f64(name, value)?; } )*
                    _ => return Err(Error::InvalidArgument(format!("unknown extract parameter {name:?}"))),
                }
                Ok(())
            }
        }
    };
}

define_params! {
    /// Number of markers on the manipulator, base to tip.
    n_markers: usize = 30,
    /// Marker hue, OpenCV units (degrees / 2, 0..180); red is 0 and wraps around 180.
    hue_centre: f64 = 0.0,
    /// Accepted hue distance from `hue_centre` (OpenCV units, wrap-around aware).
    hue_tol: f64 = 14.0,
    /// Minimum HSV saturation (0..1).
    sat_min: f64 = 0.40,
    /// Minimum HSV value (0..255).
    val_min: f64 = 50.0,
    /// Minimum chroma max(R,G,B) - min(R,G,B) of a marker pixel (0..255); also its centroid weight floor.
    chroma_min: f64 = 40.0,
    /// Centroid weights are `chroma - edge_chroma` over the blob and a one-pixel rim around it
    /// (hue-gated), so the faint anti-aliased edge counts and the centroid stays unbiased.
    edge_chroma: f64 = 8.0,
    /// A blob must hold at least one pixel of this chroma (rejects faint reddish patches).
    seed_chroma: f64 = 90.0,
    /// Smallest blob, px (absolute floor).
    area_min_px: f64 = 5.0,
    /// Largest blob, px (absolute ceiling).
    area_max_px: f64 = 1500.0,
    /// Blobs smaller than this fraction of the median marker area are dropped.
    area_rel_min: f64 = 0.25,
    /// Blobs larger than this multiple of the median marker area are dropped (after splitting).
    area_rel_max: f64 = 3.2,
    /// Largest ratio of principal standard deviations of a kept single blob.
    elong_max: f64 = 3.0,
    /// A blob smaller than this fraction of the median marker area may be a partly hidden
    /// marker (occluded edge, glare): a blurred disc of the markers' fitted radius and blur, cut
    /// by a straight edge, is fitted to its chroma, and its centre replaces the centroid when
    /// it explains the pixels clearly better than a whole disc (`discfit`; 0 disables). Whole
    /// markers on the simulator's frames measure 0.94 of the median area at the 1st percentile.
    partial_area_ratio: f64 = 0.93,
    /// A blob below the median area and more elongated than this (major / minor std) is also
    /// tried as a partly hidden marker: a disc cut near its edge loses little area but turns
    /// into a segment (whole markers measured at most 1.19 on the simulator's frames).
    /// `partial_area_ratio = 0` disables both tests.
    partial_elong_min: f64 = 1.15,
    /// A blob at least this multiple of the median area and elongated is tried as k touching
    /// markers (kept where each junction shows a marker boundary: `segment::split_px`). 1.3
    /// since that check: on the blind renderer's limb validation draw it removed the one
    /// misordered frame that 1.55 left (bright markers there are larger than the median).
    split_area_ratio: f64 = 1.3,
    /// Minimum elongation (major / minor std) for a split.
    split_elong_min: f64 = 1.35,
    /// Marker area, px, used where an image has too few compact blobs to measure its own
    /// (most of its markers merged into runs); 0 = the learned colour model's median area of
    /// the markers it chained (none without a model: the image's blobs then set it anyway).
    marker_area_fallback_px: f64 = 0.0,
    /// More candidate blobs than this in one image rejects the frame (`too_many_blobs`).
    max_blobs: usize = 2000,
    /// Expected marker spacing in the image, px (0 = estimated per image from nearest neighbours).
    spacing_px: f64 = 0.0,
    /// Search radius around the predicted next marker, as a fraction of the spacing.
    search_radius: f64 = 0.45,
    /// Largest distance of marker 1 from the base anchor, as a fraction of the spacing.
    anchor_radius: f64 = 0.6,
    /// Beam width of the chain search.
    beam_width: usize = 16,
    /// Largest number of markers a chain may skip (hidden markers).
    max_missing: usize = 3,
    /// Cost of skipping a marker, in units of (deviation / spacing)^2.
    miss_cost: f64 = 0.6,
    /// Largest turn between consecutive chain steps, rad.
    max_turn_rad: f64 = 0.45,
    /// Refine linear triangulation by Gauss-Newton on the reprojection error.
    refine: bool = true,
    /// Iterations of the undistortion fixed point (OpenCV uses 5; more only matters for strong lenses).
    undistort_iters: usize = 20,
    /// Largest distance of a right marker from the epipolar line of its left partner, px.
    epipolar_tol_px: f64 = 1.5,
    /// Largest RMS reprojection error of a kept marker, px.
    reproj_tol_px: f64 = 1.0,
    /// Smallest continuity tolerance: distance of a marker from the arc through its neighbours, mm.
    continuity_floor_mm: f64 = 0.15,
    /// Continuity tolerance in robust standard deviations of the frame's arc residuals.
    continuity_k: f64 = 6.0,
    /// Largest relative deviation of a marker spacing from the frame's median spacing.
    spacing_tol: f64 = 0.35,
    /// Outliers a frame may have and still be kept by substitution. Outside `strict` mode each
    /// substituted marker must have measured neighbours (both sides, or three on one side at
    /// an end) and no two may be adjacent: their arc is then fixed by measured markers.
    max_substituted: usize = 3,
    /// Longest run of adjacent substituted markers inside the chain (outside `strict` mode).
    /// A run of two needs two measured markers on each side, and the two arcs that substitute
    /// each of its markers (through two measured markers on one side and one on the other)
    /// must agree within the frame's continuity tolerance. 1 = no two adjacent.
    max_adjacent: usize = 2,
    /// A marker that fails in stereo but is seen whole in exactly one view (the other view's
    /// blob missing, searched for, refit, partly hidden or cut from a split blob) is placed on
    /// that view's ray (depth from the bend plane and the arc through its neighbours) and
    /// kept, source `one_view`, if it passes the suspects' continuity tolerance; it counts
    /// against `max_substituted` but not as a substitute. Off in `strict` mode.
    one_view: bool = true,
    /// A kept marker whose blob is not whole in a view (split, searched, refit, partly hidden)
    /// is refined, once the frame's checks are made, along the whole view's ray (or the depth
    /// direction where neither view is whole): its stereo depth, the bend plane and the arc
    /// through its neighbours, weighted by their variances (the stereo one from the frame's
    /// epipolar distances of such pairs), by at most half the continuity tolerance.
    plane_refine: bool = true,
    /// The paper's rule: at most one substituted marker per frame (overrides `max_substituted`).
    strict: bool = false,
    /// Look for a marker missing in one view in a small window around its predicted position
    /// (chain neighbours, other view's epipolar line) with relaxed colour thresholds.
    targeted_search: bool = true,
    /// Radius of that window, as a fraction of the marker spacing.
    targeted_radius: f64 = 0.5,
    /// A frame that fails with more outliers than it may substitute is tried once more with
    /// the two views' chains re-aligned by a monotone sequence alignment on the epipolar
    /// distance (an extra fragment in one view skipped, a marker missing in one view a gap).
    /// Off by default: on the blind renderer's validation3 hard set it kept 21 more frames, 7
    /// of them one slot off (about 1 mm in depth) yet passing every check.
    realign: bool = false,
    /// Hold a marker whose blob centre in either view came from the occluded-disc fit (a
    /// partly hidden or glint-cut disc) to half the continuity tolerance, as a searched marker
    /// is: such a centre can sit a pixel off along the epipolar line, which no stereo test sees.
    refit_strict: bool = true,
    /// An end marker (base or tip) is substituted by extrapolating the arc through its three
    /// neighbours, which multiplies their noise about 4.4-fold. The same extrapolation is
    /// tried one and two slots inward, where the markers were measured: the substitution is
    /// kept only when the RMS of those two misses is at most this fraction of the frame's 3-D
    /// marker spacing (half a spacing off is a misordered marker). 0 disables the check.
    end_check_tol: f64 = 0.25,
    /// Frames sampled (evenly) to locate the base anchor when none is given.
    anchor_frames: usize = 24,
}

impl Params {
    /// Substitutions a frame may have: one in strict mode, else `max_substituted`.
    pub fn substitution_limit(&self) -> usize {
        if self.strict {
            self.max_substituted.min(1)
        } else {
            self.max_substituted
        }
    }

    /// Check ranges; the message names the parameter.
    pub fn validate(&self) -> Result<()> {
        let bad =
            |name: &str, why: &str| Err(Error::InvalidArgument(format!("parameter {name}: {why}")));
        if self.n_markers < 3 {
            return bad("n_markers", "at least 3 markers are needed");
        }
        if !(0.0..180.0).contains(&self.hue_centre) {
            return bad("hue_centre", "must be in [0, 180)");
        }
        if !(0.0..=90.0).contains(&self.hue_tol) {
            return bad("hue_tol", "must be in [0, 90]");
        }
        if !(0.0..=1.0).contains(&self.sat_min) {
            return bad("sat_min", "must be in [0, 1]");
        }
        if self.chroma_min < 1.0 || self.seed_chroma < self.chroma_min {
            return bad("chroma_min", "must be >= 1 and <= seed_chroma");
        }
        if self.area_min_px < 1.0 || self.area_max_px <= self.area_min_px {
            return bad("area_max_px", "must exceed area_min_px >= 1");
        }
        if !(self.marker_area_fallback_px >= 0.0 && self.marker_area_fallback_px.is_finite()) {
            return bad(
                "marker_area_fallback_px",
                "must be >= 0 (0 = the learned colour model's)",
            );
        }
        if self.spacing_px < 0.0 {
            return bad("spacing_px", "must be >= 0 (0 = automatic)");
        }
        if self.search_radius <= 0.0 || self.search_radius >= 1.0 {
            return bad("search_radius", "must be in (0, 1)");
        }
        if self.beam_width == 0 {
            return bad("beam_width", "must be >= 1");
        }
        if self.undistort_iters == 0 {
            return bad("undistort_iters", "must be >= 1");
        }
        if self.targeted_radius <= 0.0 || self.targeted_radius > 1.0 {
            return bad("targeted_radius", "must be in (0, 1]");
        }
        if !(0.0..=1.0).contains(&self.end_check_tol) {
            return bad("end_check_tol", "must be in [0, 1] (0 disables the check)");
        }
        if !(1..=2).contains(&self.max_adjacent) {
            return bad("max_adjacent", "must be 1 or 2");
        }
        if self.epipolar_tol_px <= 0.0
            || self.reproj_tol_px <= 0.0
            || self.continuity_floor_mm <= 0.0
        {
            return bad("epipolar_tol_px", "tolerances must be > 0");
        }
        Ok(())
    }

    /// Build from `(name, value)` pairs over the defaults, then validate.
    pub fn from_pairs<'a>(pairs: impl IntoIterator<Item = (&'a str, f64)>) -> Result<Self> {
        let mut p = Params::default();
        for (k, v) in pairs {
            p.set(k, v)?;
        }
        p.validate()?;
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_round_trips_through_get_and_set() {
        let mut p = Params::default();
        for name in Params::NAMES {
            let v = p.get(name).unwrap();
            p.set(name, v).unwrap();
        }
        assert_eq!(p, Params::default());
        assert!(p.validate().is_ok());
    }

    #[test]
    fn unknown_and_ill_typed_values_are_rejected_with_the_name() {
        let err = Params::from_pairs([("no_such", 1.0)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("no_such"), "{err}");
        let err = Params::from_pairs([("n_markers", 2.5)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("n_markers"), "{err}");
        let err = Params::from_pairs([("refine", 3.0)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("refine"), "{err}");
        assert!(Params::from_pairs([("hue_centre", 200.0)]).is_err());
    }
}
