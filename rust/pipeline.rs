//! The per-frame pipeline (decode -> segment -> chain -> stereo -> outliers) and its parallel
//! driver over a chunk of frame pairs.
//!
//! Bad frames are data: every pair yields a [`FrameResult`] with a status and a reason; only
//! unusable arguments (a bad calibration, bad parameters, a thread pool that cannot start) are
//! errors. Parallelism uses a rayon pool built per call with the caller's thread count, never
//! the global pool (a live global pool deadlocks processes forked later, e.g. by a torch
//! DataLoader).

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::align::{realign_slots, AlignCosts};
use crate::chain::{estimate_spacing, find_ends, find_ends_with, order_chain, order_chain_with};
use crate::colour::ColourModel;
use crate::curve::{
    arc_point, bend_plane, continuity_flags_with, continuity_tolerance, place_on_ray, predict,
    predict_with_gain, residual_median,
};
use crate::error::{Error, Result};
use crate::imageio::{decode, FrameBuffer, ReadFailure, RgbImage};
use crate::numerics::{add, dot, median, norm, scale, sub};
use crate::params::Params;
use crate::search::{onto_epipolar, predict_slot, relaxed, search_marker};
use crate::segment::{segment_with, Segmentation};
use crate::stereo::{StereoRig, Vec3};

/// Frame status codes (`markers.frames.parquet` column `status`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum FrameStatus {
    Ok = 0,
    Substituted = 1,
    Rejected = 2,
}

impl FrameStatus {
    pub const NAMES: [&'static str; 3] = ["ok", "substituted", "rejected"];
}

/// Why a frame was rejected (`markers.frames.parquet` column `reason`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Reason {
    None = 0,
    MissingLeftImage,
    MissingRightImage,
    ReadError,
    DecodeError,
    WrongImageSize,
    NoMarkers,
    TooManyBlobs,
    ChainNotFound,
    TooManyOutliers,
}

impl Reason {
    pub const NAMES: [&'static str; 10] = [
        "",
        "missing_left_image",
        "missing_right_image",
        "read_error",
        "decode_error",
        "wrong_image_size",
        "no_markers",
        "too_many_blobs",
        "chain_not_found",
        "too_many_outliers",
    ];
}

/// Base anchors: expected image position of marker 1 in each view, px.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchors {
    pub left: [f64; 2],
    pub right: [f64; 2],
}

/// How a marker of a kept frame was obtained (`markers.parquet` column `source`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum MarkerSource {
    /// Triangulated from two blobs of the main segmentation.
    Measured = 0,
    /// As measured, but at least one view's blob is a part of a merged blob split in k.
    Split = 1,
    /// At least one view's centroid came from the targeted search.
    Searched = 2,
    /// Placed on the constant-curvature arc through its neighbours (not measured).
    Substituted = 3,
    /// Measured, in a frame whose chain could not be ordered on its own in at least one view:
    /// that view's blobs were assigned to the markers by the solved neighbouring frames'
    /// positions (the second, tracking pass).
    Tracked = 4,
    /// Measured in one view only (the other view's blob was missing or suspect): placed on
    /// that view's ray at the depth the bend plane and the arc through its neighbours agree
    /// on ([`crate::curve::place_on_ray`]), then held to the suspects' continuity tolerance.
    OneView = 5,
}

impl MarkerSource {
    pub const NAMES: [&'static str; 6] = [
        "measured",
        "split",
        "searched",
        "substituted",
        "tracked",
        "one_view",
    ];
}

/// Per-view marker positions of the solved neighbouring frames, px (None where a marker was
/// not measured): the prior of the tracking pass.
#[derive(Clone, Debug, PartialEq)]
pub struct Prior {
    pub left: Vec<Option<[f64; 2]>>,
    pub right: Vec<Option<[f64; 2]>>,
}

impl Prior {
    /// The prior for frame `i` from its kept neighbours `i - 1` and `i + 1` in `results`: their
    /// mean per marker where both measured it (linear motion cancels at 15 Hz), else the one
    /// that did. None when neither neighbour was kept.
    pub fn from_neighbours(results: &[FrameResult], i: usize) -> Option<Prior> {
        let kept = |j: usize| {
            results
                .get(j)
                .filter(|r| r.status != FrameStatus::Rejected && !r.markers.is_empty())
        };
        let prev = i.checked_sub(1).and_then(kept);
        let next = kept(i + 1);
        if prev.is_none() && next.is_none() {
            return None;
        }
        let n = prev.or(next).map(|r| r.markers.len()).unwrap_or(0);
        let seen = |m: &MarkerRow, left: bool| {
            let q = if left { m.uv_left } else { m.uv_right };
            (!m.substituted && q[0].is_finite() && q[1].is_finite()).then_some(q)
        };
        let view = |left: bool| -> Vec<Option<[f64; 2]>> {
            (0..n)
                .map(|k| {
                    let a = prev
                        .and_then(|r| r.markers.get(k))
                        .and_then(|m| seen(m, left));
                    let b = next
                        .and_then(|r| r.markers.get(k))
                        .and_then(|m| seen(m, left));
                    match (a, b) {
                        (Some(a), Some(b)) => Some([0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]),
                        (a, b) => a.or(b),
                    }
                })
                .collect()
        };
        Some(Prior {
            left: view(true),
            right: view(false),
        })
    }
}

/// Assign blobs to marker slots by a prior (one position per slot, px): each blob to at most
/// one slot, nearest pairs first, within `radius_frac` of the prior's median marker spacing.
/// None when fewer than half the slots are assigned (the prior does not describe this frame).
pub fn chain_from_prior(
    blobs: &[[f64; 2]],
    prior: &[Option<[f64; 2]>],
    radius_frac: f64,
) -> Option<Vec<i64>> {
    let mut gaps: Vec<f64> = prior
        .windows(2)
        .filter_map(|w| match (w[0], w[1]) {
            (Some(a), Some(b)) => Some(d2(a, b)),
            _ => None,
        })
        .collect();
    let radius = radius_frac * median(&mut gaps)?;
    let mut cand: Vec<(f64, usize, usize)> = Vec::new();
    for (k, q) in prior.iter().enumerate() {
        let Some(q) = q else { continue };
        for (b, x) in blobs.iter().enumerate() {
            let d = d2(*q, *x);
            if d <= radius {
                cand.push((d, k, b));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut slots = vec![-1i64; prior.len()];
    let mut used = vec![false; blobs.len()];
    for (_, k, b) in cand {
        if slots[k] < 0 && !used[b] {
            slots[k] = b as i64;
            used[b] = true;
        }
    }
    let n = slots.iter().filter(|&&s| s >= 0).count();
    (2 * n >= prior.len()).then_some(slots)
}

/// One marker of a kept frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkerRow {
    /// mm, left camera frame.
    pub xyz: Vec3,
    /// Measured centroids, px in the original images (NaN where the marker was not seen).
    pub uv_left: [f64; 2],
    pub uv_right: [f64; 2],
    /// RMS reprojection error over both views, px (NaN when substituted).
    pub reproj_err: f64,
    pub substituted: bool,
    pub source: MarkerSource,
}

/// Everything known about one frame pair.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameResult {
    pub status: FrameStatus,
    pub reason: Reason,
    /// Free-text detail for a rejection (decoder message, sizes), for inspection only.
    pub detail: String,
    pub n_left: usize,
    pub n_right: usize,
    pub n_outliers: usize,
    /// Largest reprojection error of a kept (non-substituted) marker, px (NaN if none).
    pub max_reproj_err: f64,
    /// `n_markers` rows for a kept frame, empty for a rejected one.
    pub markers: Vec<MarkerRow>,
    pub blobs_left: Vec<[f64; 2]>,
    pub blobs_right: Vec<[f64; 2]>,
    /// Blob index per marker slot (-1 = not found); empty when no chain was built.
    pub chain_left: Vec<i64>,
    pub chain_right: Vec<i64>,
    /// 1-based markers judged outliers.
    pub outliers: Vec<usize>,
    /// Markers found by the targeted search (either view) and kept as measured.
    pub n_searched: usize,
    /// Markers measured from a part of a split merged blob (either view).
    pub n_split: usize,
    /// Markers kept through the tracking pass (source `tracked`).
    pub n_tracked: usize,
    /// Markers measured in one view only (source `one_view`).
    pub n_one_view: usize,
    /// Kept only after the two views' chains were re-aligned ([`crate::align`]).
    pub realigned: bool,
}

impl FrameResult {
    fn rejected(reason: Reason, detail: String) -> Self {
        Self {
            status: FrameStatus::Rejected,
            reason,
            detail,
            n_left: 0,
            n_right: 0,
            n_outliers: 0,
            max_reproj_err: f64::NAN,
            markers: Vec::new(),
            blobs_left: Vec::new(),
            blobs_right: Vec::new(),
            chain_left: Vec::new(),
            chain_right: Vec::new(),
            outliers: Vec::new(),
            n_searched: 0,
            n_split: 0,
            n_tracked: 0,
            n_one_view: 0,
            realigned: false,
        }
    }
}

/// Fill the empty slots of one view's chain by the targeted search; returns which slots were
/// filled so. `other`: the other view's chain positions (normalised coordinates) for the
/// epipolar constraint.
#[allow(clippy::too_many_arguments)]
fn fill_by_search(
    img: &RgbImage,
    p: &Params,
    gains: Option<[f64; 3]>,
    seg: &Segmentation,
    slots: &mut [i64],
    blobs: &mut Vec<[f64; 2]>,
    split: &mut Vec<bool>,
    other: &[Option<[f64; 2]>],
    rig: &StereoRig,
    is_left: bool,
    hint: Option<&[Option<[f64; 2]>]>,
) -> Vec<bool> {
    let n = slots.len();
    let mut found = vec![false; n];
    if !slots.iter().any(|&s| s < 0) {
        return found;
    }
    let pos: Vec<Option<[f64; 2]>> = slots
        .iter()
        .map(|&s| (s >= 0).then(|| blobs[s as usize]))
        .collect();
    let chain_pts: Vec<[f64; 2]> = pos.iter().flatten().copied().collect();
    let Some(spacing) = estimate_spacing(&chain_pts) else {
        return found;
    };
    let q = relaxed(p);
    let e = rig.essential();
    let cam = if is_left { &rig.left } else { &rig.right };
    let mut filled = pos.clone();
    for k in 0..n {
        if slots[k] >= 0 {
            continue;
        }
        let from_hint = hint.and_then(|h| h.get(k).copied().flatten());
        let Some(mut pred) = from_hint.or_else(|| predict_slot(&pos, k)) else {
            continue;
        };
        if let Some(o) = other[k] {
            pred = onto_epipolar(cam, pred, o, &e, is_left, p.undistort_iters);
        }
        let others: Vec<[f64; 2]> = filled
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != k)
            .filter_map(|(_, q)| *q)
            .collect();
        // A blob of the main segmentation that the chain left unused (a turn it would not
        // take) is the marker's full-threshold measurement: taken before any pixel search.
        if let Some(b) = unused_blob_near(blobs, slots, pred, p.targeted_radius * spacing, &others)
        {
            slots[k] = b as i64;
            filled[k] = Some(blobs[b]);
            found[k] = true;
            continue;
        }
        if let Some(f) = search_marker(
            img,
            &q,
            gains,
            pred,
            p.targeted_radius * spacing,
            &others,
            seg.median_area,
            k > 0 && k + 1 < n,
        ) {
            slots[k] = blobs.len() as i64;
            blobs.push([f.u, f.v]);
            split.push(false);
            filled[k] = Some([f.u, f.v]);
            found[k] = true;
        }
    }
    found
}

/// The blob nearest `pred` within `radius` px that no slot uses and that is nearer `pred`
/// than every other chain marker (`others`), if any.
fn unused_blob_near(
    blobs: &[[f64; 2]],
    slots: &[i64],
    pred: [f64; 2],
    radius: f64,
    others: &[[f64; 2]],
) -> Option<usize> {
    let mut used = vec![false; blobs.len()];
    for &s in slots.iter().filter(|&&s| s >= 0) {
        used[s as usize] = true;
    }
    (0..blobs.len())
        .filter(|&i| !used[i])
        .map(|i| (d2(blobs[i], pred), i))
        .filter(|&(d, i)| d <= radius && others.iter().all(|o| d2(*o, blobs[i]) > d))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, i)| i)
}

/// Substituted markers are trustworthy when the arc through them is fixed by measured
/// markers: an isolated one with measured neighbours on both sides or (at an end) three in a
/// row on its one side; with `max_adjacent` >= 2 also a pair inside the chain with two
/// measured markers on each side (its arcs are checked by [`pair_arc_disagreements`]). Longer
/// runs are not.
fn substitutions_trustworthy(flags: &[bool], max_adjacent: usize) -> bool {
    let n = flags.len();
    let ok = |j: usize| j < n && !flags[j];
    let mut k = 0;
    while k < n {
        if !flags[k] {
            k += 1;
            continue;
        }
        let mut e = k;
        while e + 1 < n && flags[e + 1] {
            e += 1;
        }
        let fine = match e - k + 1 {
            1 => {
                let inner = k > 0 && k + 1 < n && ok(k - 1) && ok(k + 1);
                let head = k == 0 && ok(1) && ok(2) && ok(3);
                let tail = k + 1 == n && k >= 3 && ok(k - 1) && ok(k - 2) && ok(k - 3);
                inner || head || tail
            }
            2 => max_adjacent >= 2 && k >= 2 && ok(k - 1) && ok(k - 2) && ok(e + 1) && ok(e + 2),
            _ => false,
        };
        if !fine {
            return false;
        }
        k = e + 1;
    }
    true
}

/// The largest disagreement, mm, between the two arcs that substitute each marker of an
/// adjacent flagged pair `(k, k + 1)` (two measured markers on each side): for `k` the arcs
/// through `(k - 2, k - 1, k + 2)` and `(k - 1, k + 2, k + 3)`, mirrored for `k + 1`. On a
/// constant-curvature stretch they agree to the markers' noise; where the curvature changes
/// across the gap (an S-bend's inflection, a contact) they part, and the mean of the two is
/// not trusted. Returns `(k, disagreement)` for each such pair.
fn pair_arc_disagreements(pts: &[Option<Vec3>], flags: &[bool]) -> Vec<(usize, f64)> {
    let n = pts.len();
    let mut out = Vec::new();
    for k in 2..n.saturating_sub(3) {
        if !(flags[k] && flags[k + 1]) {
            continue;
        }
        let idx = [k - 2, k - 1, k + 2, k + 3];
        let Some(q) = idx.iter().map(|&j| pts[j]).collect::<Option<Vec<Vec3>>>() else {
            continue;
        };
        let f =
            |js: [usize; 3], ps: [Vec3; 3], t: usize| arc_point(js.map(|j| j as f64), ps, t as f64);
        let mut d: f64 = 0.0;
        for t in [k, k + 1] {
            let a = f([idx[0], idx[1], idx[2]], [q[0], q[1], q[2]], t);
            let b = f([idx[1], idx[2], idx[3]], [q[1], q[2], q[3]], t);
            d = d.max(norm(&sub(&a, &b)));
        }
        out.push((k, d));
    }
    out
}

/// How well the arc extrapolation that would substitute end marker `k` (0 or n - 1) works on
/// this frame: the same extrapolation (the arc through three consecutive measured markers, one
/// slot on) aimed at the measured markers one and two slots inward of `k`; the RMS of the two
/// misses over the frame's median 3-D spacing of consecutive unflagged markers. An
/// extrapolation multiplies its markers' noise about 4.4-fold, so noisy markers near an end
/// (dim, partly hidden) can put the substitute half a spacing off, nearer its neighbour's
/// position than its own: this samples that error where the truth is measured. None when the
/// five markers inward of `k` are not all measured and unflagged (nothing to check it on).
fn end_extrapolation_miss(pts: &[Option<Vec3>], flags: &[bool], k: usize) -> Option<f64> {
    let n = pts.len();
    if n < 6 || (k != 0 && k + 1 != n) {
        return None;
    }
    let usable = |j: usize| if flags[j] { None } else { pts[j] };
    // Slot `s` steps inward of the end.
    let inward = |s: usize| if k == 0 { s } else { n - 1 - s };
    let mut ss = 0.0;
    for s in 1..=2 {
        let t = inward(s);
        let src = [inward(s + 3), inward(s + 2), inward(s + 1)];
        let q = [usable(src[0])?, usable(src[1])?, usable(src[2])?];
        let guess = arc_point(src.map(|j| j as f64), q, t as f64);
        ss += norm(&sub(&guess, &usable(t)?)).powi(2);
    }
    let mut gaps: Vec<f64> = (1..n)
        .filter_map(|j| match (usable(j - 1), usable(j)) {
            (Some(a), Some(b)) => Some(norm(&sub(&b, &a))),
            _ => None,
        })
        .collect();
    let spacing = median(&mut gaps)?;
    (spacing > 0.0).then(|| (0.5 * ss).sqrt() / spacing)
}

/// Process one decoded pair. `colour`: the recording's learned colour model (None: the fixed
/// thresholds of `p`).
pub fn process_images(
    left: &RgbImage,
    right: &RgbImage,
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
) -> FrameResult {
    process_images_with(left, right, rig, anchors, p, colour, None)
}

/// [`process_images`] with the tracking prior of the solved neighbouring frames: a view whose
/// chain cannot be ordered on its own takes its marker slots from the prior
/// ([`chain_from_prior`]), and the targeted search looks where the prior puts a missing marker.
pub fn process_images_with(
    left: &RgbImage,
    right: &RgbImage,
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
    prior: Option<&Prior>,
) -> FrameResult {
    for (img, name) in [(left, "left"), (right, "right")] {
        if img.width != rig.width || img.height != rig.height {
            return FrameResult::rejected(
                Reason::WrongImageSize,
                format!(
                    "{name} image is {}x{}, calibration is {}x{}",
                    img.width, img.height, rig.width, rig.height
                ),
            );
        }
    }
    let (pl, gl) = match colour {
        Some(c) => {
            let (q, g) = c.for_camera(0, p);
            (q, Some(g))
        }
        None => (p.clone(), None),
    };
    let (pr, gr) = match colour {
        Some(c) => {
            let (q, g) = c.for_camera(1, p);
            (q, Some(g))
        }
        None => (p.clone(), None),
    };
    let sl = segment_with(left, &pl, gl);
    let sr = segment_with(right, &pr, gr);
    let mut out = FrameResult::rejected(Reason::None, String::new());
    out.n_left = sl.blobs.len();
    out.n_right = sr.blobs.len();
    out.blobs_left = sl.blobs.iter().map(|b| [b.u, b.v]).collect();
    out.blobs_right = sr.blobs.iter().map(|b| [b.u, b.v]).collect();
    let partial_l: Vec<bool> = sl.blobs.iter().map(|b| b.partial).collect();
    let partial_r: Vec<bool> = sr.blobs.iter().map(|b| b.partial).collect();
    let refit_l: Vec<bool> = sl.blobs.iter().map(|b| b.refit).collect();
    let refit_r: Vec<bool> = sr.blobs.iter().map(|b| b.refit).collect();
    if sl.too_many || sr.too_many {
        out.reason = Reason::TooManyBlobs;
        out.detail = format!("more than {} candidate blobs", p.max_blobs);
        return out;
    }
    if sl.blobs.is_empty() || sr.blobs.is_empty() {
        out.reason = Reason::NoMarkers;
        return out;
    }
    let n = p.n_markers;
    // A view whose chain skips more markers than allowed (dim markers the segmentation did
    // not reach) is ordered with up to n / 4 gaps, never more than two in a row, if
    // the targeted search then finds enough of them (checked after the search).
    let loose_missing = loose_missing(p);
    let ordered = |blobs: &[[f64; 2]], anchor: [f64; 2], pv: Option<&Vec<Option<[f64; 2]>>>| {
        match order_chain(blobs, anchor, p) {
            Some(c) => Some((c.slots, false)),
            None => pv
                .filter(|v| v.len() == n)
                .and_then(|v| chain_from_prior(blobs, v, p.targeted_radius))
                .map(|s| (s, true))
                .or_else(|| {
                    (loose_missing > p.max_missing)
                        .then(|| order_chain_with(blobs, anchor, p, loose_missing))
                        .flatten()
                        .map(|c| (c.slots, false))
                }),
        }
    };
    let (Some((slots_l, tracked_l)), Some((slots_r, tracked_r))) = (
        ordered(&out.blobs_left, anchors.left, prior.map(|q| &q.left)),
        ordered(&out.blobs_right, anchors.right, prior.map(|q| &q.right)),
    ) else {
        out.reason = Reason::ChainNotFound;
        return out;
    };
    // Set when a solve fails only because an end marker's substitute could not be checked:
    // re-aligning the chains cannot make that end trustworthy, and a re-alignment that shifts
    // the end stretch by a slot to avoid the substitution would be misordered.
    let end_unchecked = std::cell::Cell::new(false);
    // Everything from the two ordered chains on: targeted search, triangulation, outliers.
    // Run once on the chains as ordered and, where that fails on outliers, once more on the
    // re-aligned chains.
    let solve = |mut slots_l: Vec<i64>,
                 mut slots_r: Vec<i64>,
                 mut out: FrameResult|
     -> FrameResult {
        let mut split_l: Vec<bool> = sl.blobs.iter().map(|b| b.split).collect();
        let mut split_r: Vec<bool> = sr.blobs.iter().map(|b| b.split).collect();
        // Slots each view's own segmentation left empty (before the targeted search).
        let gap_l: Vec<bool> = slots_l.iter().map(|&s| s < 0).collect();
        let gap_r: Vec<bool> = slots_r.iter().map(|&s| s < 0).collect();
        let hint_l = prior.filter(|_| tracked_l).map(|q| q.left.as_slice());
        let hint_r = prior.filter(|_| tracked_r).map(|q| q.right.as_slice());
        let mut searched_l = vec![false; n];
        let mut searched_r = vec![false; n];
        if p.targeted_search {
            let norm_of =
                |slots: &[i64], blobs: &[[f64; 2]], left_cam: bool| -> Vec<Option<[f64; 2]>> {
                    let cam = if left_cam { &rig.left } else { &rig.right };
                    slots
                        .iter()
                        .map(|&s| {
                            (s >= 0).then(|| {
                                let b = blobs[s as usize];
                                cam.undistort(b[0], b[1], p.undistort_iters)
                            })
                        })
                        .collect()
                };
            let nr = norm_of(&slots_r, &out.blobs_right, false);
            searched_l = fill_by_search(
                left,
                &pl,
                gl,
                &sl,
                &mut slots_l,
                &mut out.blobs_left,
                &mut split_l,
                &nr,
                rig,
                true,
                hint_l,
            );
            let nl = norm_of(&slots_l, &out.blobs_left, true);
            searched_r = fill_by_search(
                right,
                &pr,
                gr,
                &sr,
                &mut slots_r,
                &mut out.blobs_right,
                &mut split_r,
                &nl,
                rig,
                false,
                hint_r,
            );
        }
        out.chain_left = slots_l.clone();
        out.chain_right = slots_r.clone();
        let gaps = |s: &[i64]| s.iter().filter(|&&x| x < 0).count();
        if (!tracked_l && gaps(&slots_l) > p.max_missing)
            || (!tracked_r && gaps(&slots_r) > p.max_missing)
        {
            out.reason = Reason::ChainNotFound;
            out.detail = format!(
                "{} / {} markers missing in the left / right chain after the targeted search",
                gaps(&slots_l),
                gaps(&slots_r)
            );
            return out;
        }
        let e = rig.essential();
        let obs = |chain: &[i64], blobs: &[[f64; 2]], k: usize| {
            (chain[k] >= 0).then(|| blobs[chain[k] as usize])
        };
        let mut flags = vec![false; n];
        let mut pts: Vec<Option<Vec3>> = vec![None; n];
        let mut reproj = vec![f64::NAN; n];
        // epipolar distance of each triangulated pair, px
        let mut epi = vec![f64::NAN; n];
        let mut uvl = vec![[f64::NAN; 2]; n];
        let mut uvr = vec![[f64::NAN; 2]; n];
        for k in 0..n {
            let (ol, or) = (
                obs(&slots_l, &out.blobs_left, k),
                obs(&slots_r, &out.blobs_right, k),
            );
            if let Some(u) = ol {
                uvl[k] = u;
            }
            if let Some(u) = or {
                uvr[k] = u;
            }
            let (Some(ul), Some(ur)) = (ol, or) else {
                flags[k] = true;
                continue;
            };
            let xl = rig.left.undistort(ul[0], ul[1], p.undistort_iters);
            let xr = rig.right.undistort(ur[0], ur[1], p.undistort_iters);
            let x = rig.triangulate(xl, xr, p.refine);
            match x {
                Some(x) if x[2] > 0.0 && x.iter().all(|v| v.is_finite()) => {
                    reproj[k] = rig.reprojection_rms(&x, ul, ur);
                    epi[k] = rig.epipolar_distance_px(&e, xl, xr);
                    if epi[k] > p.epipolar_tol_px || reproj[k] > p.reproj_tol_px {
                        flags[k] = true;
                    }
                    pts[k] = Some(x);
                }
                _ => flags[k] = true,
            }
        }
        // Measurements the continuity check holds to a tighter tolerance: found by the targeted
        // search (relaxed thresholds admit a partly washed-out marker).
        let partial_of = |slots: &[i64], partial: &[bool], k: usize| {
            slots[k] >= 0 && partial.get(slots[k] as usize).copied().unwrap_or(false)
        };
        // Found by the search, or a blob whose centre came from the occluded-disc fit (a
        // partly hidden or glint-cut disc): either can sit a pixel off along the epipolar
        // line.
        let suspect: Vec<bool> = (0..n)
            .map(|k| {
                searched_l[k]
                    || searched_r[k]
                    || (p.refit_strict
                        && (partial_of(&slots_l, &refit_l, k) || partial_of(&slots_r, &refit_r, k)))
            })
            .collect();
        // A view's blob is whole when it is a plain blob of the main segmentation: not found
        // by the search, not refit, not partly hidden, not a part of a split blob.
        let whole = |slots: &[i64], searched: &[bool], marks: [&[bool]; 3], k: usize| {
            slots[k] >= 0 && !searched[k] && marks.iter().all(|m| !partial_of(slots, m, k))
        };
        let whole_l: Vec<bool> = (0..n)
            .map(|k| whole(&slots_l, &searched_l, [&partial_l, &refit_l, &split_l], k))
            .collect();
        let whole_r: Vec<bool> = (0..n)
            .map(|k| whole(&slots_r, &searched_r, [&partial_r, &refit_r, &split_r], k))
            .collect();
        // The viewing ray (left camera frame) through marker k's centroid in one view.
        let ray_of = |right: bool, k: usize| {
            let (cam, u) = if right {
                (&rig.right, uvr[k])
            } else {
                (&rig.left, uvl[k])
            };
            rig.ray(right, cam.undistort(u[0], u[1], p.undistort_iters))
        };
        let limit = p.substitution_limit();
        let mut resid: Vec<f64> = Vec::new();
        if flags.iter().filter(|f| **f).count() <= limit {
            resid = continuity_flags_with(
                &pts,
                &mut flags,
                p.continuity_floor_mm,
                p.continuity_k,
                p.spacing_tol,
                limit,
                &suspect,
            );
        }
        // The tip marker beyond a missing neighbour is checked only by extrapolating the arc two
        // slots, whose noise is of the size of the errors to catch. Where its view shows the
        // signature of an occluder (the neighbour missing in the same view where the tip's blob
        // looks partly hidden or had to be searched for), its centroid may be pulled by a pixel
        // along the epipolar line: it is not kept unverified (the frame is rejected unless it can
        // be substituted). The base marker is held by the anchor.
        if n >= 2 {
            let (end, nb) = (n - 1, n - 2);
            let cut_in = |slots: &[i64], partial: &[bool], searched: &[bool], gap: &[bool]| {
                gap[nb] && (searched[end] || partial_of(slots, partial, end))
            };
            if cut_in(&slots_l, &partial_l, &searched_l, &gap_l)
                || cut_in(&slots_r, &partial_r, &searched_r, &gap_r)
            {
                flags[end] = true;
            }
        }
        // A marker that failed in stereo but is seen well in exactly one view (the other view's
        // blob missing, searched for, refit, partly hidden or cut from a split blob) is placed
        // on that view's ray and checked like a searched marker; it is then a measurement the
        // substitutions may lean on, not a substitute.
        let mut one_view = vec![false; n];
        // which view a one-view marker was placed from (true = right)
        let mut one_view_right = vec![false; n];
        let n_flagged = flags.iter().filter(|f| **f).count();
        if p.one_view && !p.strict && n_flagged > 0 && n_flagged <= limit {
            let plane = bend_plane(&pts, &flags);
            let med = residual_median(&resid).unwrap_or(p.continuity_floor_mm);
            let mut pts1 = pts.clone();
            let mut flags1 = flags.clone();
            for k in (0..n).filter(|&k| flags[k]) {
                let (wl, wr) = (whole_l[k], whole_r[k]);
                if wl == wr {
                    continue;
                }
                let Some((prior, gain)) = predict_with_gain(&pts, &flags, k) else {
                    continue;
                };
                let (o, d) = ray_of(!wl, k);
                let sd = med * gain / std::f64::consts::SQRT_2;
                pts1[k] = Some(place_on_ray(o, d, &[(prior, sd)], plane.as_ref()));
                flags1[k] = false;
                one_view[k] = true;
                one_view_right[k] = !wl;
            }
            if one_view.iter().any(|&b| b) {
                // held to the suspects' half tolerance: searched, refit, or seen in one view
                let held: Vec<bool> = (0..n).map(|k| suspect[k] || one_view[k]).collect();
                let resid1 = continuity_flags_with(
                    &pts1,
                    &mut flags1,
                    p.continuity_floor_mm,
                    p.continuity_k,
                    p.spacing_tol,
                    limit,
                    &held,
                );
                for k in 0..n {
                    if one_view[k] && flags1[k] {
                        one_view[k] = false;
                        pts1[k] = pts[k];
                    }
                }
                pts = pts1;
                flags = flags1;
                resid = resid1;
            }
        }
        let n_one_view = one_view.iter().filter(|b| **b).count();
        out.outliers = (0..n).filter(|&k| flags[k]).map(|k| k + 1).collect();
        out.n_outliers = out.outliers.len();
        if out.n_outliers + n_one_view > limit {
            out.reason = Reason::TooManyOutliers;
            out.detail = if n_one_view > 0 {
                format!(
                    "{} outlier markers, {n_one_view} of them seen in one view only",
                    out.n_outliers + n_one_view
                )
            } else {
                format!("{} outlier markers", out.n_outliers)
            };
            return out;
        }
        if out.n_outliers > limit {
            out.reason = Reason::TooManyOutliers;
            out.detail = format!("{} outlier markers", out.n_outliers);
            return out;
        }
        if out.n_outliers > 1 && !substitutions_trustworthy(&flags, p.max_adjacent) {
            out.reason = Reason::TooManyOutliers;
            out.detail = format!(
                "{} outlier markers, some adjacent or without measured neighbours",
                out.n_outliers
            );
            return out;
        }
        // The arcs that substitute an adjacent pair lean on its two flanking markers more than
        // an isolated substitute leans on its neighbours, and a flank's own continuity check is
        // weak (its arc bridges the pair): where a flank is not a plain measurement (searched
        // for, refit, or a fragment of a split blob) the two arcs must agree within half the
        // tolerance, as a suspect marker's residual must.
        let plain = |k: usize| {
            !suspect[k]
                && !one_view[k]
                && !partial_of(&slots_l, &split_l, k)
                && !partial_of(&slots_r, &split_r, k)
        };
        // The frame's continuity tolerance, as the check above set it.
        let med = residual_median(&resid).unwrap_or(0.0);
        for (k, d) in pair_arc_disagreements(&pts, &flags) {
            let k_sigma = if plain(k - 1) && plain(k + 2) {
                p.continuity_k
            } else {
                0.5 * p.continuity_k
            };
            let tol = continuity_tolerance(p.continuity_floor_mm, k_sigma, med);
            if d > tol {
                out.reason = Reason::TooManyOutliers;
                out.detail = format!(
                    "adjacent outlier markers {} and {}: the two arcs that would substitute \
                     them disagree by {d:.3} mm (tolerance {tol:.3} mm)",
                    k + 1,
                    k + 2
                );
                return out;
            }
        }
        // A substitute beside a marker seen in one view leans on it: where the pair's two arcs
        // can be drawn through measured markers, they must agree within the suspects' half
        // tolerance, as a substituted pair's must (a split fragment 0.56 mm off beyond such a
        // pair put its substitute 0.48 mm off on validation draw 1403).
        if n_one_view > 0 && out.n_outliers > 0 {
            let either: Vec<bool> = (0..n).map(|k| flags[k] || one_view[k]).collect();
            let tol = continuity_tolerance(p.continuity_floor_mm, 0.5 * p.continuity_k, med);
            for (k, d) in pair_arc_disagreements(&pts, &either) {
                let mixed = (flags[k] && one_view[k + 1]) || (one_view[k] && flags[k + 1]);
                let drawn = [k - 2, k - 1, k + 2, k + 3].iter().all(|&j| !either[j]);
                if mixed && drawn && d > tol {
                    out.reason = Reason::TooManyOutliers;
                    out.detail = format!(
                        "markers {} and {} (one substituted, one seen in one view): the two \
                         arcs through their neighbours disagree by {d:.3} mm (tolerance \
                         {tol:.3} mm)",
                        k + 1,
                        k + 2
                    );
                    return out;
                }
            }
        }
        if p.end_check_tol > 0.0 {
            for k in [0, n - 1].into_iter().filter(|&k| flags[k]) {
                let miss = end_extrapolation_miss(&pts, &flags, k);
                if miss.is_none_or(|m| m > p.end_check_tol) {
                    end_unchecked.set(true);
                    out.reason = Reason::TooManyOutliers;
                    out.detail = match miss {
                        Some(m) => format!(
                            "end marker {} cannot be substituted: the arc extrapolation misses \
                             its measured neighbours by {m:.2} spacings (RMS)",
                            k + 1
                        ),
                        None => format!(
                            "end marker {} cannot be substituted: too few measured neighbours \
                             to check the arc extrapolation on",
                            k + 1
                        ),
                    };
                    return out;
                }
            }
        }
        // A kept marker whose blob is not whole in a view (split, searched, refit, partly
        // hidden) has a less sure stereo depth (its spread estimated from this frame's epipolar
        // distances of such pairs); the bend plane and the arc through its neighbours give two
        // more estimates of it. It is refined along the whole view's ray where one view is
        // whole, along the depth direction where neither is. The decisions above are made on
        // the stereo points; a refinement that moves a marker by more than the suspects'
        // continuity tolerance is not taken.
        // the points the checks above were made on: substitutes are drawn through these
        let checked = pts.clone();
        if p.plane_refine {
            let rms = |sel: &dyn Fn(usize) -> bool| {
                let v: Vec<f64> = (0..n)
                    .filter(|&k| !flags[k] && !one_view[k] && epi[k].is_finite() && sel(k))
                    .map(|k| epi[k].powi(2))
                    .collect();
                (v.len() >= 3).then(|| (v.iter().sum::<f64>() / v.len() as f64).sqrt())
            };
            let s_whole = rms(&|k| whole_l[k] && whole_r[k]);
            let s_part = rms(&|k| whole_l[k] != whole_r[k]);
            let spread_px = match (s_whole, s_part) {
                (Some(w), Some(q)) => Some(q.max(w)),
                (Some(w), None) => Some(2.0 * w),
                _ => None,
            };
            let plane = bend_plane(&pts, &flags);
            let tol = continuity_tolerance(p.continuity_floor_mm, 0.5 * p.continuity_k, med);
            let refine: Vec<usize> = (0..n)
                // kept and measured in stereo, with at least one view's blob not whole
                .filter(|&k| !(flags[k] || one_view[k] || whole_l[k] && whole_r[k]))
                .collect();
            if let (Some(spread_px), false) = (spread_px, refine.is_empty()) {
                let before = pts.clone();
                let (ol, _) = rig.ray(false, [0.0, 0.0]);
                let (or, _) = rig.ray(true, [0.0, 0.0]);
                let between = scale(&add(&ol, &or), 0.5);
                for k in refine {
                    let Some(x) = before[k] else { continue };
                    // The direction to refine along: the whole view's ray; where neither view
                    // is whole, the depth direction (from between the two cameras), where the
                    // disparity of two unsure centroids errs most.
                    let one = whole_l[k] || whole_r[k];
                    let (o, d) = if one {
                        ray_of(whole_r[k], k)
                    } else {
                        let v = sub(&x, &between);
                        (between, scale(&v, 1.0 / norm(&v)))
                    };
                    // The stereo depth's spread along it: the pixels a 2 mm step moves the
                    // point in the unsure view(s), per pixel of centroid spread.
                    let s0 = dot(&sub(&x, &o), &d);
                    let (a0, b0) = rig.project(&add(&o, &scale(&d, s0 - 1.0)));
                    let (a1, b1) = rig.project(&add(&o, &scale(&d, s0 + 1.0)));
                    let step = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
                    let (px, unsure) = match (whole_l[k], whole_r[k]) {
                        (true, _) => (step(b0, b1), 1.0),
                        (_, true) => (step(a0, a1), 1.0),
                        _ => (step(a0, a1) + step(b0, b1), std::f64::consts::SQRT_2),
                    };
                    if px < 1e-6 {
                        continue;
                    }
                    let mut priors = vec![(x, 2.0 / px * spread_px * unsure)];
                    if let Some((q, gain)) =
                        predict_with_gain(&before, &flags, k).filter(|_| med > 0.0)
                    {
                        priors.push((q, med * gain / std::f64::consts::SQRT_2));
                    }
                    let y = place_on_ray(o, d, &priors, plane.as_ref());
                    if norm(&sub(&y, &x)) <= tol {
                        pts[k] = Some(y);
                        reproj[k] = rig.reprojection_rms(&y, uvl[k], uvr[k]);
                    }
                }
            }
        }
        let mut markers = Vec::with_capacity(n);
        for k in 0..n {
            if flags[k] {
                let Some(x) = predict(&checked, &flags, k) else {
                    out.reason = Reason::TooManyOutliers;
                    out.detail = format!("marker {} has too few neighbours to substitute", k + 1);
                    return out;
                };
                markers.push(MarkerRow {
                    xyz: x,
                    uv_left: uvl[k],
                    uv_right: uvr[k],
                    reproj_err: f64::NAN,
                    substituted: true,
                    source: MarkerSource::Substituted,
                });
            } else if one_view[k] {
                out.n_one_view += 1;
                // the other view's blob (missing or suspect) was not used
                let unused = [f64::NAN; 2];
                let (uv_left, uv_right) = if one_view_right[k] {
                    (unused, uvr[k])
                } else {
                    (uvl[k], unused)
                };
                markers.push(MarkerRow {
                    xyz: pts[k].unwrap(),
                    uv_left,
                    uv_right,
                    reproj_err: f64::NAN,
                    substituted: false,
                    source: MarkerSource::OneView,
                });
            } else {
                let is_split = split_l[slots_l[k] as usize] || split_r[slots_r[k] as usize];
                let source = if tracked_l || tracked_r {
                    out.n_tracked += 1;
                    MarkerSource::Tracked
                } else if searched_l[k] || searched_r[k] {
                    out.n_searched += 1;
                    MarkerSource::Searched
                } else if is_split {
                    out.n_split += 1;
                    MarkerSource::Split
                } else {
                    MarkerSource::Measured
                };
                markers.push(MarkerRow {
                    xyz: pts[k].unwrap(),
                    uv_left: uvl[k],
                    uv_right: uvr[k],
                    reproj_err: reproj[k],
                    substituted: false,
                    source,
                });
            }
        }
        out.max_reproj_err = markers
            .iter()
            .filter(|m| !m.substituted)
            .map(|m| m.reproj_err)
            .fold(f64::NAN, f64::max);
        out.status = if out.n_outliers > 0 {
            FrameStatus::Substituted
        } else {
            FrameStatus::Ok
        };
        out.markers = markers;
        out
    };
    let first = solve(slots_l.clone(), slots_r.clone(), out.clone());
    if !p.realign || first.reason != Reason::TooManyOutliers || end_unchecked.get() {
        return first;
    }
    // The chains may be out of register (one view off by a slot over a stretch): align the
    // segmentation's own chains on the epipolar distance and try once more. Only a frame
    // that would be rejected pays for this.
    let ul: Vec<[f64; 2]> = out
        .blobs_left
        .iter()
        .map(|b| rig.left.undistort(b[0], b[1], p.undistort_iters))
        .collect();
    let ur: Vec<[f64; 2]> = out
        .blobs_right
        .iter()
        .map(|b| rig.right.undistort(b[0], b[1], p.undistort_iters))
        .collect();
    let e = rig.essential();
    let costs = AlignCosts::for_tolerance(p.epipolar_tol_px);
    let Some((al, ar)) = realign_slots(&slots_l, &slots_r, &costs, |a, b| {
        rig.epipolar_distance_px(&e, ul[a], ur[b])
    }) else {
        return first;
    };
    if al == slots_l && ar == slots_r {
        return first;
    }
    let mut second = solve(al, ar, out);
    if second.status == FrameStatus::Rejected {
        return first;
    }
    second.realigned = true;
    second
}

fn failure(side_missing: Reason, f: ReadFailure) -> FrameResult {
    let _ = side_missing;
    match f {
        ReadFailure::Read(m) => FrameResult::rejected(Reason::ReadError, m),
        ReadFailure::Decode(m) => FrameResult::rejected(Reason::DecodeError, m),
    }
}

/// The shared frame path: a missing image is a rejection; otherwise both are loaded (left
/// first) and processed. A load failure carries its own message.
fn process_loaded<'a, 'b>(
    left: Option<impl FnOnce() -> std::result::Result<RgbImage<'a>, ReadFailure>>,
    right: Option<impl FnOnce() -> std::result::Result<RgbImage<'b>, ReadFailure>>,
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
    prior: Option<&Prior>,
) -> FrameResult {
    let Some(load_left) = left else {
        return FrameResult::rejected(Reason::MissingLeftImage, String::new());
    };
    let Some(load_right) = right else {
        return FrameResult::rejected(Reason::MissingRightImage, String::new());
    };
    let l = match load_left() {
        Ok(i) => i,
        Err(f) => return failure(Reason::None, f),
    };
    let r = match load_right() {
        Ok(i) => i,
        Err(f) => return failure(Reason::None, f),
    };
    process_images_with(&l, &r, rig, anchors, p, colour, prior)
}

/// Process one pair given as encoded bytes (`None` = that image is missing).
pub fn process_bytes(
    left: Option<&[u8]>,
    right: Option<&[u8]>,
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
) -> FrameResult {
    process_loaded(
        left.map(|b| move || decode(b).map_err(|f| prefix(f, "left"))),
        right.map(|b| move || decode(b).map_err(|f| prefix(f, "right"))),
        rig,
        anchors,
        p,
        colour,
        None,
    )
}

fn prefix(f: ReadFailure, what: &str) -> ReadFailure {
    match f {
        ReadFailure::Read(m) => ReadFailure::Read(format!("{what}: {m}")),
        ReadFailure::Decode(m) => ReadFailure::Decode(format!("{what}: {m}")),
    }
}

fn with_path(f: ReadFailure, path: &Path) -> ReadFailure {
    match f {
        ReadFailure::Decode(m) => ReadFailure::Decode(format!("{}: {m}", path.display())),
        other => other,
    }
}

/// A deferred read of `path` into `buffer`; the image borrows the buffer.
fn read_into<'a>(
    buffer: &'a mut FrameBuffer,
    path: &'a Path,
) -> impl FnOnce() -> std::result::Result<RgbImage<'a>, ReadFailure> + 'a {
    move || buffer.read(path).map_err(|f| with_path(f, path))
}

/// Process one pair given as paths (`None` = that image is missing), decoding into `buffers`
/// (left, right), which are reused from pair to pair on one thread.
pub fn process_paths(
    left: Option<&Path>,
    right: Option<&Path>,
    buffers: &mut [FrameBuffer; 2],
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
) -> FrameResult {
    process_paths_with(left, right, buffers, rig, anchors, p, colour, None)
}

/// [`process_paths`] with a tracking prior (see [`process_images_with`]).
#[allow(clippy::too_many_arguments)]
pub fn process_paths_with(
    left: Option<&Path>,
    right: Option<&Path>,
    buffers: &mut [FrameBuffer; 2],
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
    prior: Option<&Prior>,
) -> FrameResult {
    let [lb, rb] = buffers;
    process_loaded(
        left.map(|lp| read_into(lb, lp)),
        right.map(|rp| read_into(rb, rp)),
        rig,
        anchors,
        p,
        colour,
        prior,
    )
}

/// Rounds of the tracking pass: a recovered frame can seed its own rejected neighbour.
const TRACK_ROUNDS: usize = 4;

/// The tracking pass over a chunk in recording order (15 Hz): frames rejected on their own
/// (no chain, too many outliers) next to a kept frame are re-run by `rerun` with the kept
/// neighbours' marker positions as the prior; a re-run that keeps the frame replaces the
/// result. Only frames whose neighbourhood changed in the previous round are re-run.
pub fn track_pass<F>(results: &mut [FrameResult], rerun: F)
where
    F: Fn(usize, &Prior) -> FrameResult + Sync,
{
    let n = results.len();
    let mut changed = vec![true; n];
    for _ in 0..TRACK_ROUNDS {
        let todo: Vec<(usize, Prior)> = (0..n)
            .filter(|&i| {
                let r = &results[i];
                r.status == FrameStatus::Rejected
                    && matches!(r.reason, Reason::ChainNotFound | Reason::TooManyOutliers)
                    && ((i > 0 && changed[i - 1]) || (i + 1 < n && changed[i + 1]))
            })
            .filter_map(|i| Prior::from_neighbours(results, i).map(|q| (i, q)))
            .collect();
        changed.iter_mut().for_each(|c| *c = false);
        let redone: Vec<(usize, FrameResult)> =
            todo.par_iter().map(|(i, q)| (*i, rerun(*i, q))).collect();
        let mut any = false;
        for (i, r) in redone {
            if r.status != FrameStatus::Rejected {
                results[i] = r;
                changed[i] = true;
                any = true;
            }
        }
        if !any {
            break;
        }
    }
}

/// A rayon pool of exactly `threads` workers (0 = one per core), private to this call.
pub fn pool(threads: usize) -> Result<rayon::ThreadPool> {
    let n = if threads == 0 {
        std::thread::available_parallelism()
            .map(|v| v.get())
            .unwrap_or(1)
    } else {
        threads
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .map_err(|e| Error::InvalidArgument(format!("cannot start {n} worker threads: {e}")))
}

/// A pair of optional paths (`None` = that image is missing).
pub type PathPair = (Option<PathBuf>, Option<PathBuf>);

/// Process a chunk of pairs in parallel, then the tracking pass ([`track_pass`]) over it in
/// input order (the chunk is a stretch of the recording); results in input order.
pub fn run_paths(
    pairs: &[PathPair],
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
    threads: usize,
) -> Result<Vec<FrameResult>> {
    p.validate()?;
    Ok(pool(threads)?.install(|| {
        let mut results: Vec<FrameResult> = pairs
            .par_iter()
            .map_init(<[FrameBuffer; 2]>::default, |buffers, (l, r)| {
                process_paths(l.as_deref(), r.as_deref(), buffers, rig, anchors, p, colour)
            })
            .collect();
        track_pass(&mut results, |i, prior| {
            let (l, r) = &pairs[i];
            let mut buffers = <[FrameBuffer; 2]>::default();
            process_paths_with(
                l.as_deref(),
                r.as_deref(),
                &mut buffers,
                rig,
                anchors,
                p,
                colour,
                Some(prior),
            )
        });
        results
    }))
}

/// Process pre-decoded pairs in parallel, then the tracking pass; results in input order.
pub fn run_images(
    pairs: &[(&RgbImage, &RgbImage)],
    rig: &StereoRig,
    anchors: &Anchors,
    p: &Params,
    colour: Option<&ColourModel>,
    threads: usize,
) -> Result<Vec<FrameResult>> {
    p.validate()?;
    Ok(pool(threads)?.install(|| {
        let mut results: Vec<FrameResult> = pairs
            .par_iter()
            .map(|(l, r)| process_images(l, r, rig, anchors, p, colour))
            .collect();
        track_pass(&mut results, |i, prior| {
            let (l, r) = pairs[i];
            process_images_with(l, r, rig, anchors, p, colour, Some(prior))
        });
        results
    }))
}

/// Result of locating the base anchors from a sample of frames.
#[derive(Clone, Debug, PartialEq)]
pub struct AnchorEstimate {
    pub anchors: Anchors,
    /// Frames whose chain ends were found in both views.
    pub frames_used: usize,
    /// Of those, frames with a chain end within half a spacing of the left anchor.
    pub support: usize,
    /// Both ends were equally stable (no motion in the sample): the base was chosen as the
    /// straighter end, which is a guess; give the anchors explicitly in that case.
    pub ambiguous: bool,
}

fn d2(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn median_point(pts: &[[f64; 2]]) -> [f64; 2] {
    let mut u: Vec<f64> = pts.iter().map(|q| q[0]).collect();
    let mut v: Vec<f64> = pts.iter().map(|q| q[1]).collect();
    [
        median(&mut u).unwrap_or(f64::NAN),
        median(&mut v).unwrap_or(f64::NAN),
    ]
}

/// Deviation of the first markers of a chain from their chord, px: a straightness measure used
/// only to break the tie when both chain ends are equally stable.
fn head_bend(chain: &[i64], blobs: &[[f64; 2]]) -> f64 {
    let pts: Vec<[f64; 2]> = chain
        .iter()
        .take(8)
        .filter(|&&s| s >= 0)
        .map(|&s| blobs[s as usize])
        .collect();
    if pts.len() < 3 {
        return f64::INFINITY;
    }
    let (a, b) = (pts[0], *pts.last().unwrap());
    let len = d2(a, b).max(1e-9);
    pts.iter()
        .map(|q| ((b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0])).abs() / len)
        .sum::<f64>()
}

/// Locate marker 1 in both views from a sample of pairs (paths), without prior knowledge.
///
/// Per frame, the best complete chain through the blobs gives two ends. The base is the fixed
/// end, so across frames the base ends pile up on one spot while the tip ends move: the left
/// anchor is the end position supported by the most frames. The right view's chain direction is
/// then the one whose markers lie on the epipolar lines of the left chain's markers (true
/// correspondence), which ties the right anchor to the same physical end.
pub fn estimate_anchors(
    pairs: &[(PathBuf, PathBuf)],
    rig: &StereoRig,
    p: &Params,
    colour: Option<&ColourModel>,
    threads: usize,
) -> Result<Option<AnchorEstimate>> {
    p.validate()?;
    let per_frame: Vec<Option<Ends>> = pool(threads)?.install(|| {
        pairs
            .par_iter()
            .map_init(<[FrameBuffer; 2]>::default, |[lb, rb], (l, r)| {
                let li = lb.read(l).ok()?;
                let ri = rb.read(r).ok()?;
                frame_ends(&li, &ri, p, colour)
            })
            .collect()
    });
    Ok(anchors_from_ends(&usable_ends(per_frame), rig, p))
}

/// Most markers a chain may skip where no chain skips at most `max_missing`: n / 4 with the
/// targeted search (the dim markers of one view it is there to find), else `max_missing`.
fn loose_missing(p: &Params) -> usize {
    if p.targeted_search {
        (p.n_markers / 4).max(p.max_missing)
    } else {
        p.max_missing
    }
}

/// The ends the anchors are voted from: the frames whose chains skip at most `max_missing`
/// markers in both views; only where no sampled frame has such chains, those that skip up
/// to n / 4 (a recording whose every frame loses dim markers in a view). The loose chains
/// are a fallback, not extra votes: where some frames are strict, frames that lost an end
/// marker would put the anchor on marker 2 (on validation draw 1403's dim-marker case they
/// outvoted the strict ones and rejected every frame).
fn usable_ends(per_frame: Vec<Option<Ends>>) -> Vec<FrameEnds> {
    let (strict, loose): (Vec<Ends>, Vec<Ends>) = per_frame
        .into_iter()
        .flatten()
        .partition(|e| matches!(e, Ends::Strict(_)));
    let pick = if strict.is_empty() { loose } else { strict };
    pick.into_iter()
        .map(|e| match e {
            Ends::Strict(f) | Ends::Loose(f) => f,
        })
        .collect()
}

/// One sampled frame's chain ends, found with at most `max_missing` skipped markers in both
/// views (`Strict`) or only with up to n / 4 in a view (`Loose`).
enum Ends {
    Strict(FrameEnds),
    Loose(FrameEnds),
}

/// Same as [`estimate_anchors`] for decoded images.
pub fn estimate_anchors_images(
    pairs: &[(&RgbImage, &RgbImage)],
    rig: &StereoRig,
    p: &Params,
    colour: Option<&ColourModel>,
) -> Option<AnchorEstimate> {
    let per_frame: Vec<Option<Ends>> = pairs
        .iter()
        .map(|(l, r)| frame_ends(l, r, p, colour))
        .collect();
    anchors_from_ends(&usable_ends(per_frame), rig, p)
}

struct FrameEnds {
    blobs_l: Vec<[f64; 2]>,
    blobs_r: Vec<[f64; 2]>,
    ends_l: ([f64; 2], [f64; 2], Vec<i64>, f64),
    ends_r: ([f64; 2], [f64; 2], Vec<i64>),
}

/// Fit the recording's colour model ([`crate::colour`]) from a sample of pairs (paths),
/// decoded in parallel. `hue`: the markers' hue when named, None for `auto`.
pub fn fit_colour_paths(
    pairs: &[(PathBuf, PathBuf)],
    p: &Params,
    hue: Option<f64>,
    threads: usize,
) -> Result<Option<ColourModel>> {
    p.validate()?;
    let pool = pool(threads)?;
    let decoded: Vec<Option<(RgbImage<'static>, RgbImage<'static>)>> = pool.install(|| {
        pairs
            .par_iter()
            .map(|(l, r)| {
                let li = crate::imageio::read_image(l).ok()?;
                let ri = crate::imageio::read_image(r).ok()?;
                Some((li, ri))
            })
            .collect()
    });
    let frames: Vec<(RgbImage, RgbImage)> = decoded.into_iter().flatten().collect();
    let left: Vec<&RgbImage> = frames.iter().map(|f| &f.0).collect();
    let right: Vec<&RgbImage> = frames.iter().map(|f| &f.1).collect();
    Ok(pool.install(|| crate::colour::fit_model(&left, &right, p, hue)))
}

fn frame_ends(
    l: &RgbImage,
    r: &RgbImage,
    p: &Params,
    colour: Option<&ColourModel>,
) -> Option<Ends> {
    // As a frame is ordered: where no chain skips at most `max_missing` markers, up to
    // [`loose_missing`].
    let loose = loose_missing(p);
    let view = |img: &RgbImage, cam: usize| {
        let (q, g) = match colour {
            Some(c) => {
                let (q, g) = c.for_camera(cam, p);
                (q, Some(g))
            }
            None => (p.clone(), None),
        };
        let seg = segment_with(img, &q, g);
        let mut blobs: Vec<[f64; 2]> = seg.blobs.iter().map(|b| [b.u, b.v]).collect();
        let (found, strict) = match find_ends(&blobs, p) {
            Some(e) => (e, true),
            None if loose > p.max_missing => (find_ends_with(&blobs, p, loose)?, false),
            None => return None,
        };
        let (a, b, mut ch) = found;
        let (a, b) = extend_chain_end(img, &q, g, &seg, &mut blobs, &mut ch, (a, b));
        Some((blobs, a, b, ch, strict))
    };
    let (bl, a, b, cl, sl) = view(l, 0)?;
    let (br, c, d, cr, sr) = view(r, 1)?;
    let ends = FrameEnds {
        blobs_l: bl,
        blobs_r: br,
        ends_l: (a, b, cl.slots, cl.spacing),
        ends_r: (c, d, cr.slots),
    };
    Some(if sl && sr {
        Ends::Strict(ends)
    } else {
        Ends::Loose(ends)
    })
}

/// A chain that ends short of `n_markers` (its last slot empty) may have lost an end marker
/// too dim for the segmentation: search for it one step beyond each end (the arc through
/// the end's neighbours extrapolated, relaxed thresholds, [`search_marker`]). A find at the
/// far end fills the empty slot; one beyond the first end is prepended (the chain shifts
/// by one, dropping its empty last slot). Without this, a base marker that no sampled frame
/// segments puts the anchor on marker 2, and every frame is ordered one marker off.
/// Returns the (possibly moved) ends.
fn extend_chain_end(
    img: &RgbImage,
    q: &Params,
    gains: Option<[f64; 3]>,
    seg: &Segmentation,
    blobs: &mut Vec<[f64; 2]>,
    ch: &mut crate::chain::Chain,
    ends: ([f64; 2], [f64; 2]),
) -> ([f64; 2], [f64; 2]) {
    let n = ch.slots.len();
    if n < 4 || *ch.slots.last().unwrap() >= 0 {
        return ends;
    }
    let relaxed_q = relaxed(q);
    let radius = q.targeted_radius * ch.spacing;
    let pos: Vec<Option<[f64; 2]>> = ch
        .slots
        .iter()
        .map(|&s| (s >= 0).then(|| blobs[s as usize]))
        .collect();
    let others: Vec<[f64; 2]> = pos.iter().flatten().copied().collect();
    let find = |pred: Option<[f64; 2]>| {
        pred.and_then(|pr| {
            search_marker(
                img,
                &relaxed_q,
                gains,
                pr,
                radius,
                &others,
                seg.median_area,
                false,
            )
        })
    };
    // The far end: the first empty slot after the last observed one.
    let last_obs = ch.slots.iter().rposition(|&s| s >= 0).unwrap_or(0);
    if last_obs + 1 < n {
        if let Some(f) = find(predict_slot(&pos, last_obs + 1)) {
            blobs.push([f.u, f.v]);
            ch.slots[last_obs + 1] = blobs.len() as i64 - 1;
            ch.n_missing = ch.n_missing.saturating_sub(1);
            return (ends.0, [f.u, f.v]);
        }
    }
    // Beyond the first end: slot -1, i.e. slot 0 of the chain shifted by one.
    let mut shifted = vec![None];
    shifted.extend(pos.iter().take(n - 1).copied());
    if let Some(f) = find(predict_slot(&shifted, 0)) {
        blobs.push([f.u, f.v]);
        ch.slots.pop();
        ch.slots.insert(0, blobs.len() as i64 - 1);
        ch.n_missing = ch.n_missing.saturating_sub(1);
        return ([f.u, f.v], ends.1);
    }
    ends
}

fn anchors_from_ends(frames: &[FrameEnds], rig: &StereoRig, p: &Params) -> Option<AnchorEstimate> {
    if frames.is_empty() {
        return None;
    }
    let mut sp: Vec<f64> = frames.iter().map(|f| f.ends_l.3).collect();
    let radius = 0.5 * median(&mut sp)?;
    let support = |q: [f64; 2]| {
        frames
            .iter()
            .filter(|f| d2(f.ends_l.0, q).min(d2(f.ends_l.1, q)) <= radius)
            .count()
    };
    let cands: Vec<[f64; 2]> = frames
        .iter()
        .flat_map(|f| [f.ends_l.0, f.ends_l.1])
        .collect();
    let mut best = (0usize, cands[0]);
    for &q in &cands {
        let s = support(q);
        if s > best.0 {
            best = (s, q);
        }
    }
    // Orient each frame's left chain so that it starts at the end nearest the chosen point.
    let orient = |f: &FrameEnds, q: [f64; 2]| d2(f.ends_l.0, q) <= d2(f.ends_l.1, q);
    let tips: Vec<[f64; 2]> = frames
        .iter()
        .map(|f| {
            if orient(f, best.1) {
                f.ends_l.1
            } else {
                f.ends_l.0
            }
        })
        .collect();
    let tip_med = median_point(&tips);
    let tip_support = tips.iter().filter(|t| d2(**t, tip_med) <= radius).count();
    let mut chosen = best.1;
    let ambiguous = tip_support * 10 >= best.0 * 8;
    if ambiguous {
        // No motion to tell the ends apart: prefer the straighter end as the base (the clamped
        // base bends least under contact); recorded as ambiguous.
        let bend = |from_best: bool| -> f64 {
            frames
                .iter()
                .map(|f| {
                    let mut slots = f.ends_l.2.clone();
                    if orient(f, best.1) != from_best {
                        slots.reverse();
                    }
                    head_bend(&slots, &f.blobs_l)
                })
                .sum()
        };
        if bend(false) < bend(true) {
            chosen = tip_med;
        }
    }
    let e = rig.essential();
    let mut bases_l = Vec::new();
    let mut bases_r = Vec::new();
    for f in frames {
        let fwd_l = orient(f, chosen);
        let mut sl = f.ends_l.2.clone();
        if !fwd_l {
            sl.reverse();
        }
        bases_l.push(if fwd_l { f.ends_l.0 } else { f.ends_l.1 });
        // Right chain direction by the epipolar constraint over all corresponding markers.
        let score = |reverse: bool| {
            let mut sr = f.ends_r.2.clone();
            if reverse {
                sr.reverse();
            }
            let mut d: Vec<f64> = sl
                .iter()
                .zip(sr.iter())
                .filter(|(a, b)| **a >= 0 && **b >= 0)
                .map(|(&a, &b)| {
                    let ul = f.blobs_l[a as usize];
                    let ur = f.blobs_r[b as usize];
                    let xl = rig.left.undistort(ul[0], ul[1], p.undistort_iters);
                    let xr = rig.right.undistort(ur[0], ur[1], p.undistort_iters);
                    rig.epipolar_distance_px(&e, xl, xr)
                })
                .collect();
            median(&mut d).unwrap_or(f64::INFINITY)
        };
        bases_r.push(if score(false) <= score(true) {
            f.ends_r.0
        } else {
            f.ends_r.1
        });
    }
    let left = median_point(&bases_l);
    let right = median_point(&bases_r);
    let support = frames
        .iter()
        .filter(|f| d2(f.ends_l.0, left).min(d2(f.ends_l.1, left)) <= radius)
        .count();
    let _ = p;
    Some(AnchorEstimate {
        anchors: Anchors { left, right },
        frames_used: frames.len(),
        support,
        ambiguous,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numerics::norm;
    use crate::segment::tests::{draw_disc, GREY, RED};
    use crate::stereo::tests::test_rig;

    /// Markers on a planar arc in a plane facing the cameras, left-frame mm.
    pub fn markers_3d(n: usize, kappa: f64) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let s = 0.6 + 1.2 * i as f64;
                let (x, y) = if kappa.abs() < 1e-12 {
                    (0.0, s)
                } else {
                    ((1.0 - (kappa * s).cos()) / kappa, (kappa * s).sin() / kappa)
                };
                [x - 2.0, y - 17.0, 300.0 + 0.05 * y]
            })
            .collect()
    }

    pub fn render(
        rig: &StereoRig,
        pts: &[Vec3],
        skip_left: &[usize],
    ) -> (RgbImage<'static>, RgbImage<'static>) {
        let mut l = RgbImage::filled(rig.width, rig.height, GREY);
        let mut r = RgbImage::filled(rig.width, rig.height, GREY);
        for (k, x) in pts.iter().enumerate() {
            let (pl, pr) = rig.project(x);
            if !skip_left.contains(&k) {
                draw_disc(&mut l, pl[0], pl[1], 3.4, RED);
            }
            draw_disc(&mut r, pr[0], pr[1], 3.4, RED);
        }
        (l, r)
    }

    /// A stereo pair of `truth` whose markers `dim` are drawn dim and brownish (chroma ~50) in
    /// the left view only.
    fn render_dim_left(
        rig: &StereoRig,
        truth: &[Vec3],
        dim: &[usize],
    ) -> (RgbImage<'static>, RgbImage<'static>) {
        let (mut l, r) = render(rig, truth, dim);
        for &k in dim {
            let (pl, _) = rig.project(&truth[k]);
            draw_disc(&mut l, pl[0], pl[1], 3.4, [150, 100, 98]);
        }
        (l, r)
    }

    /// Thresholds under which a dim, brownish marker (chroma ~50) is no seed of the main
    /// segmentation but passes the targeted search's relaxed floors.
    fn dim_search_params() -> Params {
        Params {
            chroma_min: 25.0,
            seed_chroma: 60.0,
            sat_min: 0.25,
            ..Params::default()
        }
    }

    /// Both anchors of `est` within 0.5 px of marker 1 of
    /// [`markers_3d`]`(30, _)` (its base does not move with the curvature).
    fn assert_anchors_on_marker_one(est: &AnchorEstimate, rig: &StereoRig) {
        let truth = anchors_of(rig, &markers_3d(30, 0.0));
        assert!(
            d2(est.anchors.left, truth.left) < 0.5 && d2(est.anchors.right, truth.right) < 0.5,
            "{est:?} vs {truth:?}"
        );
    }

    fn anchors_of(rig: &StereoRig, pts: &[Vec3]) -> Anchors {
        let (pl, pr) = rig.project(&pts[0]);
        Anchors {
            left: pl,
            right: pr,
        }
    }

    #[test]
    fn clean_pair_is_triangulated_to_the_truth() {
        let rig = test_rig();
        let p = Params::default();
        let truth = markers_3d(30, 0.03);
        let (l, r) = render(&rig, &truth, &[]);
        let res = process_images(&l, &r, &rig, &anchors_of(&rig, &truth), &p, None);
        assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
        assert_eq!(res.markers.len(), 30);
        for (m, t) in res.markers.iter().zip(truth.iter()) {
            // Centroid error of ~0.02 px becomes ~0.01-0.05 mm in depth at 300 mm.
            assert!(
                norm(&crate::numerics::sub(&m.xyz, t)) < 0.1,
                "{m:?} vs {t:?}"
            );
            assert!(m.reproj_err < 0.2);
        }
    }

    #[test]
    fn a_marker_hidden_in_one_view_is_placed_on_the_other_views_ray() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.035);
        for hidden in [0usize, 12, 29] {
            let (l, r) = render(&rig, &truth, &[hidden]);
            let a = anchors_of(&rig, &truth);
            let res = process_images(&l, &r, &rig, &a, &Params::default(), None);
            assert_eq!(res.status, FrameStatus::Ok, "hidden {hidden}: {res:?}");
            assert!(res.outliers.is_empty() && res.n_one_view == 1, "{res:?}");
            let m = res.markers[hidden];
            assert_eq!(m.source, MarkerSource::OneView);
            assert!(!m.substituted && m.uv_left[0].is_nan() && m.uv_right[0].is_finite());
            // The right view fixes it across its ray and the bend plane along it: as exact as
            // a stereo measurement (the arc alone is 0.1-0.3 mm off at the ends).
            let err = norm(&crate::numerics::sub(&m.xyz, &truth[hidden]));
            assert!(err < 0.05, "hidden {hidden}: {err:.3} mm");
        }
    }

    #[test]
    fn without_one_view_a_hidden_marker_is_substituted_on_the_arc() {
        let rig = test_rig();
        let p = Params {
            one_view: false,
            ..Params::default()
        };
        let truth = markers_3d(30, 0.035);
        for hidden in [0usize, 12, 29] {
            let (l, r) = render(&rig, &truth, &[hidden]);
            let res = process_images(&l, &r, &rig, &anchors_of(&rig, &truth), &p, None);
            assert_eq!(
                res.status,
                FrameStatus::Substituted,
                "hidden {hidden}: {res:?}"
            );
            assert_eq!(res.outliers, vec![hidden + 1]);
            let m = res.markers[hidden];
            assert!(
                m.substituted
                    && m.reproj_err.is_nan()
                    && m.uv_left[0].is_nan()
                    && m.uv_right[0].is_finite()
            );
            assert!(
                norm(&crate::numerics::sub(&m.xyz, &truth[hidden])) < 0.3,
                "hidden {hidden}: {m:?}"
            );
        }
    }

    #[test]
    fn two_hidden_markers_are_substituted_without_one_view_and_reject_in_strict_mode() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.02);
        let (l, r) = render(&rig, &truth, &[5, 20]);
        let a = anchors_of(&rig, &truth);
        let subst = Params {
            one_view: false,
            ..Params::default()
        };
        // Kept with exactly these (0-based) markers substituted, each within 0.3 mm.
        let substituted_near_truth = |res: &FrameResult, ks: &[usize]| {
            assert_eq!(res.status, FrameStatus::Substituted, "{res:?}");
            assert_eq!(res.outliers, ks.iter().map(|k| k + 1).collect::<Vec<_>>());
            for &k in ks {
                let m = res.markers[k];
                assert_eq!(m.source, MarkerSource::Substituted);
                assert!(
                    norm(&crate::numerics::sub(&m.xyz, &truth[k])) < 0.3,
                    "{m:?}"
                );
            }
        };
        let res = process_images(&l, &r, &rig, &a, &subst, None);
        substituted_near_truth(&res, &[5, 20]);
        // strict mode: the paper's one substitution, no one-view markers
        let strict = Params {
            strict: true,
            ..Params::default()
        };
        let res = process_images(&l, &r, &rig, &a, &strict, None);
        assert_eq!(
            (res.status, res.reason),
            (FrameStatus::Rejected, Reason::TooManyOutliers)
        );
        assert!(res.markers.is_empty());
        // Two adjacent hidden markers inside the chain: substituted on the arcs through two
        // measured markers on each side (with `max_adjacent = 1`, the rule before, rejected).
        let (l, r) = render(&rig, &truth, &[5, 6]);
        let res = process_images(&l, &r, &rig, &a, &subst, None);
        substituted_near_truth(&res, &[5, 6]);
        let no_pairs = Params {
            max_adjacent: 1,
            ..subst.clone()
        };
        let res = process_images(&l, &r, &rig, &a, &no_pairs, None);
        assert_eq!(
            (res.status, res.reason),
            (FrameStatus::Rejected, Reason::TooManyOutliers)
        );
        // Three in a row: never substituted.
        let (l, r) = render(&rig, &truth, &[5, 6, 7]);
        let res = process_images(&l, &r, &rig, &a, &subst, None);
        assert_eq!(res.status, FrameStatus::Rejected, "{res:?}");
        // Seen whole in the right view, an adjacent pair is kept from its rays, both measured
        // (none substituted); four such markers are over `max_substituted`.
        let (l, r) = render(&rig, &truth, &[5, 6]);
        let res = process_images(&l, &r, &rig, &a, &Params::default(), None);
        assert_eq!(
            (res.status, res.n_one_view),
            (FrameStatus::Ok, 2),
            "{res:?}"
        );
        for (m, t) in res.markers[5..7].iter().zip(&truth[5..7]) {
            assert_eq!(m.source, MarkerSource::OneView);
            assert!(norm(&crate::numerics::sub(&m.xyz, t)) < 0.05);
        }
        let (l, r) = render(&rig, &truth, &[5, 12, 20, 25]);
        let res = process_images(&l, &r, &rig, &a, &Params::default(), None);
        assert_eq!(res.status, FrameStatus::Rejected, "{res:?}");
    }

    #[test]
    fn substitution_runs_need_measured_neighbours() {
        let f = |set: &[usize]| {
            let mut v = vec![false; 12];
            for &k in set {
                v[k] = true;
            }
            v
        };
        assert!(substitutions_trustworthy(&f(&[3]), 2));
        assert!(substitutions_trustworthy(&f(&[0, 5]), 2));
        assert!(substitutions_trustworthy(&f(&[4, 5]), 2));
        assert!(!substitutions_trustworthy(&f(&[4, 5]), 1));
        // A pair needs two measured markers on each side.
        assert!(!substitutions_trustworthy(&f(&[1, 2]), 2));
        assert!(substitutions_trustworthy(&f(&[4, 5, 8]), 2));
        assert!(!substitutions_trustworthy(&f(&[4, 5, 7]), 2));
        assert!(!substitutions_trustworthy(&f(&[10, 11]), 2));
        assert!(!substitutions_trustworthy(&f(&[4, 5, 6]), 2));
    }

    #[test]
    fn a_pair_across_a_change_of_curvature_is_not_substituted() {
        // Unit-spaced points on a circle of radius 5 mm: both arcs agree.
        let circle = |k: usize, r: f64| {
            let t = k as f64 / r;
            [r * t.sin(), r * (1.0 - t.cos()), 0.0]
        };
        let mut pts: Vec<Option<Vec3>> = (0..12).map(|k| Some(circle(k, 5.0))).collect();
        let mut flags = vec![false; 12];
        flags[5] = true;
        flags[6] = true;
        let [(k, d)] = pair_arc_disagreements(&pts, &flags)[..] else {
            panic!("one pair expected");
        };
        assert_eq!(k, 5);
        assert!(d < 1e-9, "{d}");
        // An inflection inside the gap: the markers from 6 on bend the other way.
        // (The mean of the two arcs is then ~0.08 mm off; they disagree by ~0.23 mm.)
        let p5 = circle(5, 5.0);
        let h: f64 = 5.0 / 5.0;
        let (tx, ty) = (h.cos(), h.sin());
        for (j, p) in pts.iter_mut().enumerate().skip(6) {
            // Mirror the circle's continuation about the tangent at marker 5.
            let c = circle(j, 5.0);
            let (dx, dy) = (c[0] - p5[0], c[1] - p5[1]);
            let along = dx * tx + dy * ty;
            let across = -dx * ty + dy * tx;
            *p = Some([
                p5[0] + along * tx + across * ty,
                p5[1] + along * ty - across * tx,
                0.0,
            ]);
        }
        let d = pair_arc_disagreements(&pts, &flags)[0].1;
        assert!(d > 0.15, "{d}");
        assert!(pair_arc_disagreements(&pts, &[false; 12]).is_empty());
    }

    #[test]
    fn a_dim_marker_is_found_by_the_targeted_search_and_kept_as_measured() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.03);
        // Marker 13 in the left view: dim and brownish (below the fixed seed chroma).
        let (l, r) = render_dim_left(&rig, &truth, &[12]);
        let p = dim_search_params();
        let res = process_images(&l, &r, &rig, &anchors_of(&rig, &truth), &p, None);
        assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
        assert_eq!(res.n_searched, 1);
        let m = res.markers[12];
        assert_eq!(m.source, MarkerSource::Searched);
        assert!(
            norm(&crate::numerics::sub(&m.xyz, &truth[12])) < 0.15,
            "{m:?}"
        );
    }

    /// Marker 13 dim in the left view (and in the right one too with `both`), drawn 0.3 px to
    /// the right in the left view (a washed-out centroid, off along the near-horizontal
    /// epipolar line, which no stereo test sees): found by the search, triangulated ~0.1 mm
    /// off in depth, within the continuity tolerance. Returns its error, mm, with the stereo
    /// point alone and with `plane_refine`.
    fn searched_marker_errors(both: bool) -> (f64, f64) {
        let rig = test_rig();
        let truth = markers_3d(30, 0.03);
        let (mut l, mut r) = render(&rig, &truth, &[12]);
        let (pl, pr) = rig.project(&truth[12]);
        draw_disc(&mut l, pl[0] + 0.3, pl[1], 3.4, [150, 100, 98]);
        if both {
            draw_disc(&mut r, pr[0], pr[1], 3.6, GREY);
            draw_disc(&mut r, pr[0], pr[1], 3.4, [150, 100, 98]);
        }
        let a = anchors_of(&rig, &truth);
        let err = |p: &Params| {
            let res = process_images(&l, &r, &rig, &a, p, None);
            assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
            assert_eq!(res.markers[12].source, MarkerSource::Searched);
            assert_eq!(res.n_searched, 1, "{res:?}");
            norm(&crate::numerics::sub(&res.markers[12].xyz, &truth[12]))
        };
        let stereo = err(&Params {
            plane_refine: false,
            ..dim_search_params()
        });
        (stereo, err(&dim_search_params()))
    }

    #[test]
    fn a_searched_marker_is_refined_along_the_whole_views_ray_or_the_depth() {
        // One view whole: it fixes the marker across its ray; neither view whole: along the
        // depth direction, where the disparity errs. The bend plane and the arc put it back.
        for (both, ratio) in [(false, 0.4), (true, 0.5)] {
            let (stereo, refined) = searched_marker_errors(both);
            assert!(stereo > 0.08, "both {both}: stereo alone {stereo:.3} mm");
            assert!(
                refined < ratio * stereo,
                "both {both}: refined {refined:.3} mm (stereo {stereo:.3})"
            );
        }
    }

    #[test]
    fn bad_inputs_are_recorded_rejections() {
        let rig = test_rig();
        let p = Params::default();
        let a = Anchors {
            left: [500.0, 300.0],
            right: [400.0, 300.0],
        };
        let blank = RgbImage::filled(rig.width, rig.height, GREY);
        assert_eq!(
            process_images(&blank, &blank, &rig, &a, &p, None).reason,
            Reason::NoMarkers
        );
        let small = RgbImage::filled(64, 48, GREY);
        assert_eq!(
            process_images(&small, &blank, &rig, &a, &p, None).reason,
            Reason::WrongImageSize
        );
        assert_eq!(
            process_bytes(None, Some(b"x"), &rig, &a, &p, None).reason,
            Reason::MissingLeftImage
        );
        assert_eq!(
            process_bytes(Some(b"x"), None, &rig, &a, &p, None).reason,
            Reason::MissingRightImage
        );
        assert_eq!(
            process_bytes(Some(b"x"), Some(b"y"), &rig, &a, &p, None).reason,
            Reason::DecodeError
        );
        let missing = process_paths(
            Some(Path::new("/nonexistent/a.png")),
            Some(Path::new("/nonexistent/b.png")),
            &mut Default::default(),
            &rig,
            &a,
            &p,
            None,
        );
        assert_eq!(missing.reason, Reason::ReadError);
    }

    #[test]
    fn anchors_are_found_from_moving_frames_and_match_marker_one() {
        let rig = test_rig();
        let p = Params::default();
        let frames: Vec<(RgbImage, RgbImage)> = [0.0, 0.015, 0.03, 0.045]
            .iter()
            .map(|&k| render(&rig, &markers_3d(30, k), &[]))
            .collect();
        let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(l, r)| (l, r)).collect();
        let est = estimate_anchors_images(&refs, &rig, &p, None).unwrap();
        assert_anchors_on_marker_one(&est, &rig);
        assert!(!est.ambiguous);
        assert_eq!(est.support, 4);
    }

    #[test]
    fn parallel_chunk_equals_serial_results() {
        let rig = test_rig();
        let p = Params::default();
        let frames: Vec<(RgbImage, RgbImage)> = [0.0, 0.02, 0.04]
            .iter()
            .map(|&k| render(&rig, &markers_3d(30, k), &[]))
            .collect();
        let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(l, r)| (l, r)).collect();
        let a = anchors_of(&rig, &markers_3d(30, 0.0));
        let par = run_images(&refs, &rig, &a, &p, None, 2).unwrap();
        let ser: Vec<FrameResult> = refs
            .iter()
            .map(|(l, r)| process_images(l, r, &rig, &a, &p, None))
            .collect();
        // Debug text compares NaN fields too.
        assert_eq!(format!("{par:?}"), format!("{ser:?}"));
    }

    #[test]
    fn a_frame_without_its_own_chain_is_recovered_from_its_neighbours() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.03);
        let a = anchors_of(&rig, &truth);
        let p = dim_search_params();
        // Eight dim markers in one view: more than even the loose chain (n / 4 gaps) skips.
        let dim = [4usize, 7, 10, 13, 16, 19, 22, 25];
        let (clean_l, clean_r) = render(&rig, &truth, &[]);
        let (l, r) = render_dim_left(&rig, &truth, &dim);
        // On its own: eight markers below the seed chroma in one view, more than a chain may
        // skip, so no chain.
        let alone = process_images(&l, &r, &rig, &a, &p, None);
        assert_eq!(alone.reason, Reason::ChainNotFound, "{alone:?}");
        let solo = run_images(&[(&l, &r)], &rig, &a, &p, None, 1).unwrap();
        assert_eq!(solo[0].reason, Reason::ChainNotFound);
        // Between two solved frames: the neighbours' positions order the blobs, the targeted
        // search finds the dim markers where the prior puts them.
        let pairs = [(&clean_l, &clean_r), (&l, &r), (&clean_l, &clean_r)];
        let res = run_images(&pairs, &rig, &a, &p, None, 2).unwrap();
        let mid = &res[1];
        assert_eq!(mid.status, FrameStatus::Ok, "{mid:?}");
        assert_eq!(mid.n_tracked, 30);
        assert!(res[0].n_tracked == 0 && res[2].n_tracked == 0);
        for (m, t) in mid.markers.iter().zip(&truth) {
            assert_eq!(m.source, MarkerSource::Tracked);
            assert!(
                norm(&crate::numerics::sub(&m.xyz, t)) < 0.15,
                "{m:?} vs {t:?}"
            );
        }
    }

    #[test]
    fn four_dim_markers_in_one_view_are_ordered_loosely_and_found_by_the_search() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.03);
        let a = anchors_of(&rig, &truth);
        let p = dim_search_params();
        let dim = [8usize, 12, 16, 20];
        let (l, r) = render_dim_left(&rig, &truth, &dim);
        let res = process_images(&l, &r, &rig, &a, &p, None);
        assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
        assert_eq!(res.n_searched, 4);
        for &k in &dim {
            assert_eq!(res.markers[k].source, MarkerSource::Searched);
        }
        for (m, t) in res.markers.iter().zip(&truth) {
            assert!(norm(&crate::numerics::sub(&m.xyz, t)) < 0.15, "{m:?}");
        }
        // Without the targeted search the loose chain is not tried.
        let off = Params {
            targeted_search: false,
            ..p.clone()
        };
        assert_eq!(
            process_images(&l, &r, &rig, &a, &off, None).reason,
            Reason::ChainNotFound
        );
    }

    #[test]
    fn a_base_marker_no_frame_segments_is_found_for_the_anchor_by_the_search() {
        let rig = test_rig();
        let p = dim_search_params();
        let frames: Vec<(RgbImage, RgbImage)> = [0.0, 0.015, 0.03, 0.045]
            .iter()
            .map(|&k| {
                let pts = markers_3d(30, k);
                let (mut l, mut r) = render(&rig, &pts[1..], &[]);
                let (pl, pr) = rig.project(&pts[0]);
                draw_disc(&mut l, pl[0], pl[1], 3.4, [150, 100, 98]);
                draw_disc(&mut r, pr[0], pr[1], 3.4, [150, 100, 98]);
                (l, r)
            })
            .collect();
        let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(l, r)| (l, r)).collect();
        let est = estimate_anchors_images(&refs, &rig, &p, None).unwrap();
        assert_anchors_on_marker_one(&est, &rig);
        // The frames are then ordered from marker 1, not one marker off.
        let res = process_images(&frames[1].0, &frames[1].1, &rig, &est.anchors, &p, None);
        assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
        let t = markers_3d(30, 0.015);
        for (m, x) in res.markers.iter().zip(&t) {
            assert!(
                norm(&crate::numerics::sub(&m.xyz, x)) < 0.15,
                "{m:?} vs {x:?}"
            );
        }
    }

    #[test]
    fn anchors_are_found_where_every_frame_loses_dim_markers_in_one_view() {
        let rig = test_rig();
        let p = dim_search_params();
        // Five dim markers in the left view of every sampled frame (more than a strict chain
        // skips), the base among them in two frames: only loose chains exist.
        let dims: [&[usize]; 4] = [
            &[3, 8, 13, 18, 23],
            &[0, 6, 11, 16, 21],
            &[4, 9, 14, 19, 24],
            &[0, 7, 12, 17, 22],
        ];
        let frames: Vec<(RgbImage, RgbImage)> = [0.0, 0.015, 0.03, 0.045]
            .iter()
            .zip(dims)
            .map(|(&k, dim)| render_dim_left(&rig, &markers_3d(30, k), dim))
            .collect();
        let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(l, r)| (l, r)).collect();
        let est = estimate_anchors_images(&refs, &rig, &p, None).unwrap();
        assert_anchors_on_marker_one(&est, &rig);
        // With the targeted search off no chain may skip that many: no anchor at all.
        let off = Params {
            targeted_search: false,
            ..p.clone()
        };
        assert!(estimate_anchors_images(&refs, &rig, &off, None).is_none());
    }

    #[test]
    fn loose_chains_do_not_outvote_strict_ones_for_the_anchor() {
        let rig = test_rig();
        let p = dim_search_params();
        // One frame with every marker; three whose left base marker and four more are dim
        // (their loose chains start at marker 2).
        let mut frames = vec![render(&rig, &markers_3d(30, 0.0), &[])];
        for k in [0.015, 0.03, 0.045] {
            frames.push(render_dim_left(
                &rig,
                &markers_3d(30, k),
                &[0, 6, 12, 18, 24],
            ));
        }
        let refs: Vec<(&RgbImage, &RgbImage)> = frames.iter().map(|(l, r)| (l, r)).collect();
        let est = estimate_anchors_images(&refs, &rig, &p, None).unwrap();
        let truth = anchors_of(&rig, &markers_3d(30, 0.0));
        assert!(
            d2(est.anchors.left, truth.left) < 0.5,
            "{est:?} vs {truth:?}"
        );
        assert_eq!(est.frames_used, 1);
    }

    #[test]
    fn unused_blobs_near_a_prediction_are_taken_nearest_first() {
        let blobs = [[10.0, 10.0], [20.0, 10.0], [23.0, 11.0], [40.0, 10.0]];
        let slots = [0i64, -1, 3];
        // Blob 1 is nearest, blob 2 also in range; blob 0 is used.
        assert_eq!(
            unused_blob_near(&blobs, &slots, [21.0, 10.0], 5.0, &[[10.0, 10.0]]),
            Some(1)
        );
        // Nothing within the radius.
        assert_eq!(
            unused_blob_near(&blobs, &slots, [30.0, 30.0], 5.0, &[]),
            None
        );
        // A blob nearer another chain marker than the prediction is that marker's.
        assert_eq!(
            unused_blob_near(&blobs, &slots, [17.0, 10.0], 4.0, &[[19.0, 10.0]]),
            None
        );
    }

    #[test]
    fn the_prior_assigns_blobs_to_slots_and_refuses_a_foreign_frame() {
        let prior: Vec<Option<[f64; 2]>> = (0..10)
            .map(|k| Some([100.0 + 10.0 * k as f64, 50.0]))
            .collect();
        // Blobs shuffled, moved by 2 px, one missing, one distractor between two markers.
        let mut blobs: Vec<[f64; 2]> = (0..10)
            .filter(|&k| k != 4)
            .map(|k| [102.0 + 10.0 * k as f64, 51.0])
            .collect();
        blobs.reverse();
        blobs.push([125.0, 58.0]);
        let slots = chain_from_prior(&blobs, &prior, 0.5).unwrap();
        let expect: Vec<i64> = (0..10)
            .map(|k: i64| match k {
                4 => -1,
                k if k < 4 => 8 - k,
                k => 9 - k,
            })
            .collect();
        assert_eq!(slots, expect);
        let far: Vec<[f64; 2]> = blobs.iter().map(|b| [b[0], b[1] + 40.0]).collect();
        assert!(chain_from_prior(&far, &prior, 0.5).is_none());
        // The neighbours' mean: a frame between two kept ones gets the midpoint.
        let row = |u: f64| MarkerRow {
            xyz: [0.0; 3],
            uv_left: [u, 1.0],
            uv_right: [u, 2.0],
            reproj_err: 0.1,
            substituted: false,
            source: MarkerSource::Measured,
        };
        let mut kept = FrameResult::rejected(Reason::None, String::new());
        kept.status = FrameStatus::Ok;
        kept.markers = vec![row(10.0), row(20.0), row(30.0)];
        let mut later = kept.clone();
        later.markers = vec![row(14.0), row(24.0), row(34.0)];
        later.markers[2].substituted = true;
        let lost = FrameResult::rejected(Reason::ChainNotFound, String::new());
        let chunk = [kept, lost.clone(), later, lost];
        let q = Prior::from_neighbours(&chunk, 1).unwrap();
        assert_eq!(
            q.left,
            vec![Some([12.0, 1.0]), Some([22.0, 1.0]), Some([30.0, 1.0])]
        );
        assert_eq!(q.right[1], Some([22.0, 2.0]));
        assert!(Prior::from_neighbours(&chunk[1..2], 0).is_none());
    }

    #[test]
    fn a_view_off_by_one_slot_is_realigned_and_kept() {
        let rig = test_rig();
        let truth = markers_3d(30, 0.03);
        let (mut l, r) = render(&rig, &truth, &[]);
        // A red disc one spacing before the base in the left view, where that view's anchor
        // points: its chain starts there and holds markers 1..29 one slot late (marker 30 is
        // left over), so every slot pairs two different markers.
        let (p0, _) = rig.project(&truth[0]);
        let (p1, _) = rig.project(&truth[1]);
        let stray = [2.0 * p0[0] - p1[0], 2.0 * p0[1] - p1[1]];
        draw_disc(&mut l, stray[0], stray[1], 3.4, RED);
        let a = Anchors {
            left: stray,
            right: anchors_of(&rig, &truth).right,
        };
        let off = Params {
            realign: false,
            ..Params::default()
        };
        let res = process_images(&l, &r, &rig, &a, &off, None);
        assert_eq!(res.status, FrameStatus::Rejected, "{res:?}");
        assert_eq!(res.reason, Reason::TooManyOutliers);
        assert!(!Params::default().realign, "off by default");
        let on = Params {
            realign: true,
            ..Params::default()
        };
        let res = process_images(&l, &r, &rig, &a, &on, None);
        assert_eq!(res.status, FrameStatus::Ok, "{res:?}");
        assert!(res.realigned);
        for (m, t) in res.markers.iter().zip(truth.iter()) {
            assert!(
                norm(&crate::numerics::sub(&m.xyz, t)) < 0.1,
                "{m:?} vs {t:?}"
            );
        }
        // A frame that passes as ordered is not touched.
        let (l, r) = render(&rig, &truth, &[]);
        let res = process_images(&l, &r, &rig, &anchors_of(&rig, &truth), &on, None);
        assert_eq!(res.status, FrameStatus::Ok);
        assert!(!res.realigned);
    }

    #[test]
    fn a_refit_marker_off_along_the_epipolar_line_is_substituted_under_refit_strict() {
        // Markers with a little depth jitter (a real frame's residual spread), one of them
        // drawn 1.2 px to the right in the left view and cut by an occluder on that side:
        // the occluded-disc fit recovers the drawn disc's centre, which is off along the
        // (near-horizontal) epipolar line, so no stereo test sees it; only the arc does.
        let rig = test_rig();
        let mut truth = markers_3d(30, 0.03);
        for (i, x) in truth.iter_mut().enumerate() {
            x[2] += 0.05 * ((i as f64) * 2.3).sin();
        }
        let k = 14usize;
        let (mut l, r) = render(&rig, &truth, &[k]);
        let (pl, _) = rig.project(&truth[k]);
        let shift = 1.2;
        draw_disc(&mut l, pl[0] + shift, pl[1], 3.4, RED);
        let (u0, v0) = ((pl[0] + shift + 1.2) as usize, pl[1] as usize);
        for y in v0 - 5..v0 + 6 {
            for x in u0..u0 + 6 {
                let i = (y * l.width + x) * 3;
                l.data.to_mut()[i..i + 3].copy_from_slice(&GREY);
            }
        }
        let a = anchors_of(&rig, &truth);
        let lax = Params {
            refit_strict: false,
            ..Params::default()
        };
        let kept = process_images(&l, &r, &rig, &a, &lax, None);
        let no_one_view = Params {
            one_view: false,
            ..Params::default()
        };
        let strict = process_images(&l, &r, &rig, &a, &no_one_view, None);
        let err = |res: &FrameResult| norm(&crate::numerics::sub(&res.markers[k].xyz, &truth[k]));
        // Held to the full tolerance it is kept, ~0.55 mm off in depth.
        assert_eq!(kept.status, FrameStatus::Ok, "{kept:?}");
        assert!(kept.outliers.is_empty() && err(&kept) > 0.4, "{kept:?}");
        // Held to half, it is substituted on the arc, near its true position.
        assert_eq!(strict.status, FrameStatus::Substituted, "{strict:?}");
        assert_eq!(strict.outliers, vec![k + 1]);
        assert_eq!(strict.markers[k].source, MarkerSource::Substituted);
        assert!(err(&strict) < 0.15, "{strict:?}");
        // By default the right view, where it is whole, places it on its ray.
        let one = process_images(&l, &r, &rig, &a, &Params::default(), None);
        assert_eq!(
            (one.status, one.n_one_view),
            (FrameStatus::Ok, 1),
            "{one:?}"
        );
        assert_eq!(one.markers[k].source, MarkerSource::OneView);
        assert!(err(&one) < 0.1, "{:.3} mm", err(&one));
        // the refit left blob it did not use is not reported
        assert!(one.markers[k].uv_left[0].is_nan() && one.markers[k].uv_right[0].is_finite());
    }

    #[test]
    fn an_end_marker_is_not_substituted_where_the_extrapolation_misses_its_neighbours() {
        // Depth alternating by +-0.08 mm from marker to marker (a noisy frame: dim markers
        // measured at 0.3-0.5 px along the epipolar line). Interior markers fit the arc
        // through their neighbours within the frame's own tolerance, but the arc extrapolated
        // to the tip amplifies the zig-zag (weights 1, -3, 3): missing in the left view, the tip
        // is substituted ~0.64 mm off unless the extrapolation is checked where the truth is
        // measured (one and two slots inward, where it misses just as much).
        let rig = test_rig();
        let mut truth = markers_3d(30, 0.03);
        for (i, x) in truth.iter_mut().enumerate() {
            x[2] += if i % 2 == 0 { 0.08 } else { -0.08 };
        }
        let tip = 29usize;
        let (l, r) = render(&rig, &truth, &[tip]);
        let a = anchors_of(&rig, &truth);
        let off = Params {
            end_check_tol: 0.0,
            one_view: false,
            ..Params::default()
        };
        let kept = process_images(&l, &r, &rig, &a, &off, None);
        assert_eq!(kept.status, FrameStatus::Substituted, "{kept:?}");
        assert_eq!(kept.outliers, vec![tip + 1]);
        let err = norm(&crate::numerics::sub(&kept.markers[tip].xyz, &truth[tip]));
        assert!(err > 0.5, "tip substituted {err:.3} mm off");
        // Rejected, and not re-aligned even where re-alignment is on.
        let realign = Params {
            realign: true,
            one_view: false,
            ..Params::default()
        };
        let checked = process_images(&l, &r, &rig, &a, &realign, None);
        assert_eq!(checked.status, FrameStatus::Rejected, "{checked:?}");
        assert_eq!(checked.reason, Reason::TooManyOutliers);
        assert!(
            checked.detail.contains("end marker 30"),
            "{}",
            checked.detail
        );
        assert!(!checked.realigned);
        // Seen in the right view, the tip is placed on its ray: the view fixes it across the
        // ray, the bend plane (whose RMS is the zig-zag) and the arc along it.
        let one = process_images(&l, &r, &rig, &a, &Params::default(), None);
        assert_eq!(one.markers[tip].source, MarkerSource::OneView, "{one:?}");
        let err = norm(&crate::numerics::sub(&one.markers[tip].xyz, &truth[tip]));
        assert!(err < 0.15, "tip from one view {err:.3} mm off");
        // The check keeps a tip substitution where the extrapolation holds (a smooth frame).
        let smooth = markers_3d(30, 0.03);
        let (l, r) = render(&rig, &smooth, &[tip]);
        let no_one_view = Params {
            one_view: false,
            ..Params::default()
        };
        let res = process_images(&l, &r, &rig, &anchors_of(&rig, &smooth), &no_one_view, None);
        assert_eq!(res.status, FrameStatus::Substituted, "{res:?}");
        assert!(norm(&crate::numerics::sub(&res.markers[tip].xyz, &smooth[tip])) < 0.15);
    }
}
