//! Colour segmentation of the markers: HSV membership with hue wrap-around, connected components
//! over run-length encoded rows, area/shape filters, intensity-weighted sub-pixel centroids and the
//! splitting of two touching markers.
//!
//! Pixel coordinates follow the gtkit convention: `(u, v)` = (column, row) with the origin at the
//! centre of the top-left pixel, so pixel `(x, y)` is the point `(x, y)`.

use crate::centre::{chroma_variance, luma_centre, LumaCentre};
use crate::discfit::{fit_disc_shape, occlusion_aware_centre, DiscShape, Sample};
use crate::imageio::RgbImage;
use crate::numerics::median;
use crate::params::Params;

/// One marker candidate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blob {
    /// Centre, px: the chroma-weighted centroid, blended with the luma centre by
    /// inverse variance (crate::centre), or the occluded-disc fit's centre (`refit`).
    pub u: f64,
    pub v: f64,
    /// Pixel count.
    pub area: f64,
    /// Sum of the centroid weights (chroma).
    pub weight: f64,
    /// Principal standard deviations of the pixel cloud, px (major >= minor).
    pub major: f64,
    pub minor: f64,
    /// True when this blob is one half of a split pair of touching markers.
    pub split: bool,
    /// True when the blob looks partly hidden (smaller or more elongated than this image's
    /// markers by the fixed ratios of the parameters): the stereo stage trusts it less.
    pub partial: bool,
    /// True when the occluded-disc fit gave the centre of a partly hidden blob.
    pub refit: bool,
}

/// Segmentation of one image.
#[derive(Clone, Debug, Default)]
pub struct Segmentation {
    /// Kept blobs, sorted by (v, u).
    pub blobs: Vec<Blob>,
    /// Connected components before filtering.
    pub n_components: usize,
    /// More candidates than `max_blobs`: the frame is unusable (blobs is empty).
    pub too_many: bool,
    /// Median area of the compact blobs (the marker size in this image), px (0 if none);
    /// the learned marker area where that segmentation was kept (see [`segment_with`]).
    pub median_area: f64,
    /// Fewer than `MIN_COMPACT` compact blobs: the image could hardly measure its markers' size.
    pub few_compact: bool,
}

/// Precomputed membership test (kept in integers where possible: this runs per pixel).
#[derive(Clone, Copy)]
pub(crate) struct Classifier {
    chroma_min: i32,
    edge: i32,
    val_min: i32,
    sat_min: f32,
    hue_centre: f32,
    hue_tol: f32,
    /// Per-channel white-balance gains in 1.7 fixed point, at most 255/128 (None: the raw
    /// bytes are used). Seven fraction bits keep byte x gain in 16 bits, so a row is balanced
    /// with 16 lanes per AVX2 instruction; the 0.4 % step moves a chroma by at most 1 DN.
    gain: Option<[u16; 3]>,
}

/// Gains this close to one are not applied (the bytes would barely change).
const GAIN_EPS: f64 = 0.004;

impl Classifier {
    pub(crate) fn new(p: &Params) -> Self {
        Self::with_gains(p, None)
    }

    pub(crate) fn with_gains(p: &Params, gains: Option<[f64; 3]>) -> Self {
        let gain = gains
            .filter(|g| g.iter().any(|x| (x - 1.0).abs() > GAIN_EPS))
            .map(|g| g.map(|x| (x.clamp(0.0, 255.0 / 128.0) * 128.0).round() as u16));
        Self {
            chroma_min: p.chroma_min.ceil() as i32,
            edge: p.edge_chroma.max(0.0).round() as i32,
            val_min: p.val_min.ceil() as i32,
            sat_min: p.sat_min as f32,
            hue_centre: p.hue_centre as f32,
            hue_tol: p.hue_tol as f32,
            gain,
        }
    }

    /// The pixel at byte offset `i`, white-balanced.
    #[inline(always)]
    pub(crate) fn px(&self, data: &[u8], i: usize) -> (u8, u8, u8) {
        let (r, g, b) = (data[i], data[i + 1], data[i + 2]);
        match self.gain {
            None => (r, g, b),
            Some(k) => (gained(r, k[0]), gained(g, k[1]), gained(b, k[2])),
        }
    }

    /// The per-byte gain pattern of a row of `w` pixels (empty without gains).
    fn gain_row(&self, w: usize) -> Vec<u16> {
        match self.gain {
            None => Vec::new(),
            Some(k) => (0..3 * w).map(|i| k[i % 3]).collect(),
        }
    }

    /// Hue of a pixel, OpenCV units (0..180), and its chroma.
    #[inline]
    pub(crate) fn hue_chroma(r: u8, g: u8, b: u8) -> (f32, i32) {
        let (ri, gi, bi) = (r as i32, g as i32, b as i32);
        let mx = ri.max(gi).max(bi);
        let c = mx - ri.min(gi).min(bi);
        if c == 0 {
            return (0.0, 0);
        }
        let cf = c as f32;
        let mut h = if mx == ri {
            60.0 * (gi - bi) as f32 / cf
        } else if mx == gi {
            120.0 + 60.0 * (bi - ri) as f32 / cf
        } else {
            240.0 + 60.0 * (ri - gi) as f32 / cf
        };
        if h < 0.0 {
            h += 360.0;
        }
        (h * 0.5, c)
    }

    /// Centroid weight of any pixel near a blob: hue-gated chroma above the edge floor.
    #[inline]
    pub(crate) fn edge_weight(&self, r: u8, g: u8, b: u8) -> f64 {
        let (ri, gi, bi) = (r as i32, g as i32, b as i32);
        let mx = ri.max(gi).max(bi);
        let c = mx - ri.min(gi).min(bi);
        if c <= self.edge || !self.hue_ok(ri, gi, bi, mx, c) {
            return 0.0;
        }
        (c - self.edge) as f64
    }

    /// Chroma of a pixel of the marker hue (any saturation), 0 for other hues.
    #[inline]
    fn gated_chroma(&self, r: u8, g: u8, b: u8) -> f64 {
        let (ri, gi, bi) = (r as i32, g as i32, b as i32);
        let mx = ri.max(gi).max(bi);
        let c = mx - ri.min(gi).min(bi);
        if c == 0 || !self.hue_ok(ri, gi, bi, mx, c) {
            0.0
        } else {
            c as f64
        }
    }

    #[inline(always)]
    fn hue_ok(&self, r: i32, g: i32, b: i32, mx: i32, c: i32) -> bool {
        // OpenCV's 8-bit hue: degrees / 2 in [0, 180).
        let cf = c as f32;
        let mut h = if mx == r {
            60.0 * (g - b) as f32 / cf
        } else if mx == g {
            120.0 + 60.0 * (b - r) as f32 / cf
        } else {
            240.0 + 60.0 * (r - g) as f32 / cf
        };
        if h < 0.0 {
            h += 360.0;
        }
        let mut dh = (h * 0.5 - self.hue_centre).abs();
        if dh > 90.0 {
            dh = 180.0 - dh;
        }
        dh <= self.hue_tol
    }

    /// Chroma of a member pixel, 0 for a non-member. Chroma is linear in the marker's coverage of
    /// a pixel blended with a grey background, which makes it the right centroid weight.
    #[inline(always)]
    pub(crate) fn weight(&self, r: u8, g: u8, b: u8) -> u16 {
        let (r, g, b) = (r as i32, g as i32, b as i32);
        let mx = r.max(g).max(b);
        let mn = r.min(g).min(b);
        let c = mx - mn;
        // Nearly every background pixel leaves here, before any division.
        if c < self.chroma_min || mx < self.val_min {
            return 0;
        }
        if (c as f32) < self.sat_min * mx as f32 {
            return 0;
        }
        if self.hue_ok(r, g, b, mx, c) {
            c as u16
        } else {
            0
        }
    }
}

#[inline(always)]
fn gained(x: u8, k: u16) -> u8 {
    ((x as u16 * k).saturating_add(64) >> 7).min(255) as u8
}

/// White-balance one row of packed RGB bytes into `out` with the per-byte gains `g`.
fn balance_row(row: &[u8], g: &[u16], out: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { balance_row_avx2(row, g, out) };
        }
    }
    balance_row_generic(row, g, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn balance_row_avx2(row: &[u8], g: &[u16], out: &mut [u8]) {
    balance_row_generic(row, g, out)
}

#[inline(always)]
fn balance_row_generic(row: &[u8], g: &[u16], out: &mut [u8]) {
    for ((o, &x), &k) in out.iter_mut().zip(row).zip(g) {
        *o = gained(x, k);
    }
}

/// Member-pixel weight map of an image (0 = background), for inspection and tests.
pub fn weight_map(img: &RgbImage, p: &Params) -> Vec<u16> {
    let cl = Classifier::new(p);
    img.data
        .chunks_exact(3)
        .map(|px| cl.weight(px[0], px[1], px[2]))
        .collect()
}

const BLOCK: usize = 16;

/// Candidate flags of one row of packed RGB bytes: `flags[j] = 1` when byte `j` differs by at
/// least `cmin` from byte `j + 1` or `j + 2`; returns whether any flag is set (`false` leaves
/// `flags` unwritten: the row holds no candidate). A pixel's chroma
/// (max - min of its channels) is the largest of its three pairwise channel differences, all
/// among these pairs and flagged at its first two bytes, so a pixel with neither flag set has
/// chroma < `cmin` and is no member; the pairs straddling two pixels can only add false hits,
/// which the exact per-pixel test rejects. Plain byte arithmetic over shifted slices, which the
/// compiler vectorises (with AVX2 where the CPU has it).
fn flag_row(row: &[u8], cmin: u8, flags: &mut [u8]) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { flag_row_avx2(row, cmin, flags) };
        }
    }
    flag_row_generic(row, cmin, flags)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn flag_row_avx2(row: &[u8], cmin: u8, flags: &mut [u8]) -> bool {
    flag_row_generic(row, cmin, flags)
}

#[inline(always)]
fn flag_row_generic(row: &[u8], cmin: u8, flags: &mut [u8]) -> bool {
    let n = row.len();
    let flags = &mut flags[..n];
    if n < 2 {
        flags.fill(0);
        return false;
    }
    // Most rows hold no candidate: find that out without writing, then flag (row now cached).
    let mut m = row[n - 2].abs_diff(row[n - 1]);
    for ((a, b), c) in row[..n - 2].iter().zip(&row[1..n - 1]).zip(&row[2..]) {
        m = m.max(a.abs_diff(*b)).max(a.abs_diff(*c));
    }
    if m < cmin {
        return false;
    }
    let mut any = 0u8;
    for (((f, a), b), c) in flags[..n - 2]
        .iter_mut()
        .zip(&row[..n - 2])
        .zip(&row[1..n - 1])
        .zip(&row[2..])
    {
        let v = (a.abs_diff(*b).max(a.abs_diff(*c)) >= cmin) as u8;
        *f = v;
        any |= v;
    }
    let v = (row[n - 2].abs_diff(row[n - 1]) >= cmin) as u8;
    flags[n - 2] = v;
    flags[n - 1] = 0;
    any |= v;
    any != 0
}

/// Whether any flag of a block is set (eight bytes at a time).
#[inline]
fn any_flag(flags: &[u8]) -> bool {
    let mut words = flags.chunks_exact(8);
    let mut acc = 0u64;
    for w in &mut words {
        acc |= u64::from_ne_bytes(w.try_into().unwrap());
    }
    acc != 0 || words.remainder().iter().any(|&f| f != 0)
}

struct Run {
    y: u32,
    x0: u32,
    x1: u32,    // inclusive
    start: u32, // index of its first weight in `weights`
}

#[derive(Clone, Copy, Default)]
struct Acc {
    n: f64,
    sw: f64,
    swx: f64,
    swy: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    maxw: u16,
    first_run: u32,
}

impl Acc {
    fn add(&mut self, x: f64, y: f64, w: f64) {
        self.n += 1.0;
        self.sw += w;
        self.swx += w * x;
        self.swy += w * y;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.sxy += x * y;
        self.syy += y * y;
    }

    /// (cxx, cxy, cyy) of the unweighted pixel cloud, each pixel a unit square (+1/12).
    fn cov(&self) -> (f64, f64, f64) {
        let mx = self.sx / self.n;
        let my = self.sy / self.n;
        (
            self.sxx / self.n - mx * mx + 1.0 / 12.0,
            self.sxy / self.n - mx * my,
            self.syy / self.n - my * my + 1.0 / 12.0,
        )
    }

    fn shape(&self) -> (f64, f64, [f64; 2]) {
        let (a, b, c) = self.cov();
        let tr = 0.5 * (a + c);
        let disc = (0.25 * (a - c) * (a - c) + b * b).sqrt();
        let l1 = (tr + disc).max(1e-12);
        let l2 = (tr - disc).max(1e-12);
        let dir = if b.abs() > 1e-12 {
            let (dx, dy) = (l1 - c, b);
            let n = (dx * dx + dy * dy).sqrt();
            [dx / n, dy / n]
        } else if a >= c {
            [1.0, 0.0]
        } else {
            [0.0, 1.0]
        };
        (l1.sqrt(), l2.sqrt(), dir)
    }

    fn blob(&self, split: bool) -> Blob {
        let (major, minor, _) = self.shape();
        Blob {
            u: self.swx / self.sw,
            v: self.swy / self.sw,
            area: self.n,
            weight: self.sw,
            major,
            minor,
            split,
            partial: false,
            refit: false,
        }
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let g = parent[parent[i as usize] as usize];
        parent[i as usize] = g;
        i = g;
    }
    i
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        // Smaller index as root keeps the labelling independent of scan details.
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi as usize] = lo;
    }
}

/// Segment the markers of one image.
///
/// Pipeline: per-pixel HSV membership (hue wrap at 0/180) -> runs per row -> 8-connected
/// components by union-find over runs (one pass, sparse: only member pixels are stored) ->
/// absolute then median-relative area filters -> elongated blobs of about twice the median area
/// are split into two touching markers by 2-means along the major axis; other elongated blobs
/// (streaks, edges of a red object) are dropped -> chroma-weighted centroids.
pub fn segment(img: &RgbImage, p: &Params) -> Segmentation {
    segment_with(img, p, None)
}

/// [`segment`] with per-channel white-balance `gains` (RGB multipliers of a learned colour
/// model, [`crate::colour`]) applied to every pixel before the membership test.
///
/// Three phases: [`scan_runs`] (membership and connectivity), [`collect_components`]
/// (per-component moments) and [`measure_blobs`] (size filters, splits, centroids).
pub fn segment_with(img: &RgbImage, p: &Params, gains: Option<[f64; 3]>) -> Segmentation {
    let cl = Classifier::with_gains(p, gains);
    let mut table = scan_runs(img, &cl);
    let comps = collect_components(&mut table);
    let seg = measure_blobs(img, &cl, p, &table, &comps, None);
    // Too few compact blobs to measure the markers' size (most merged into runs, each
    // elongated): the median of the runs' own areas can make every run one "marker", none
    // split and all dropped. The marker area learned from this camera's chained frames is
    // tried too, and the segmentation nearer the expected marker count kept (ties: the
    // image's own scale; on the blind renderer's limb draws the learned area alone shifted
    // a chain where the runs' scale had split them right).
    let fallback = p.marker_area_fallback_px;
    if seg.few_compact && fallback > 0.0 && !seg.too_many {
        let alt = measure_blobs(img, &cl, p, &table, &comps, Some(fallback));
        let miss = |s: &Segmentation| s.blobs.len().abs_diff(p.n_markers);
        if miss(&alt) < miss(&seg) {
            return alt;
        }
    }
    seg
}

/// Member pixels of one image as runs per row, their weights, and the union-find forest that
/// joins 8-connected runs.
struct RunTable {
    runs: Vec<Run>,
    /// Membership weight of every member pixel, run after run (`Run::start` indexes it).
    weights: Vec<u16>,
    parent: Vec<u32>,
}

/// Phase 1: per-pixel membership row by row (under the classifier's gains), runs of members,
/// and 8-connectivity between the runs of consecutive rows by union-find.
fn scan_runs(img: &RgbImage, cl: &Classifier) -> RunTable {
    let (w, h) = (img.width, img.height);
    let mut runs: Vec<Run> = Vec::new();
    let mut weights: Vec<u16> = Vec::new();
    let mut parent: Vec<u32> = Vec::new();
    let mut prev = 0..0usize;
    let cmin = cl.chroma_min.clamp(1, 255) as u8;
    let mut flags = vec![0u8; w * 3];
    let mut balanced = if cl.gain.is_some() {
        vec![0u8; w * 3]
    } else {
        Vec::new()
    };
    let gain_row = cl.gain_row(w);
    for y in 0..h {
        let raw = &img.data[y * w * 3..(y + 1) * w * 3];
        // A per-row white balance (one multiply per byte, vectorised) keeps the chroma bound
        // of the row filter exact under the learned gains.
        let row: &[u8] = if cl.gain.is_some() {
            balance_row(raw, &gain_row, &mut balanced);
            &balanced
        } else {
            raw
        };
        let cur_start = runs.len();
        let mut open = false;
        // Nearly all pixels are grey: a branch-free bound on the chroma of every pixel of the
        // row leaves only the pixels near a coloured one, in the few blocks of 16 pixels that
        // hold any, to the exact per-pixel test (a member needs chroma >= chroma_min).
        if !flag_row(row, cmin, &mut flags) {
            prev = runs.len()..runs.len();
            continue;
        }
        for (b, block) in row.chunks(BLOCK * 3).enumerate() {
            let bf = &flags[b * BLOCK * 3..b * BLOCK * 3 + block.len()];
            if !any_flag(bf) {
                open = false;
                continue;
            }
            for (k, px) in block.chunks_exact(3).enumerate() {
                let x = b * BLOCK + k;
                let wt = if bf[3 * k] | bf[3 * k + 1] != 0 {
                    cl.weight(px[0], px[1], px[2])
                } else {
                    0
                };
                if wt > 0 {
                    if !open {
                        let id = runs.len() as u32;
                        runs.push(Run {
                            y: y as u32,
                            x0: x as u32,
                            x1: x as u32,
                            start: weights.len() as u32,
                        });
                        parent.push(id);
                        open = true;
                    } else {
                        runs.last_mut().unwrap().x1 = x as u32;
                    }
                    weights.push(wt);
                } else {
                    open = false;
                }
            }
        }
        let cur = cur_start..runs.len();
        // 8-connectivity: runs touch when their column spans overlap after widening by one.
        let mut j = prev.start;
        for i in cur.clone() {
            let (x0, x1) = (runs[i].x0, runs[i].x1);
            while j < prev.end && runs[j].x1 + 1 < x0 {
                j += 1;
            }
            let mut k = j;
            while k < prev.end && runs[k].x0 <= x1 + 1 {
                union(&mut parent, i as u32, k as u32);
                k += 1;
            }
        }
        prev = cur;
    }
    RunTable {
        runs,
        weights,
        parent,
    }
}

/// Connected components with their moments, and each component's runs as a linked list.
struct Components {
    /// Numbered in order of their first run (scan order).
    accs: Vec<Acc>,
    /// Next run of the same component (`u32::MAX` ends the list), starting at `Acc::first_run`.
    next_run: Vec<u32>,
}

/// Phase 2: resolve the union-find roots and accumulate each component's weighted moments.
fn collect_components(table: &mut RunTable) -> Components {
    let RunTable {
        runs,
        weights,
        parent,
    } = table;
    let mut comp_of_root = vec![u32::MAX; runs.len()];
    let mut accs: Vec<Acc> = Vec::new();
    let mut next_run = vec![u32::MAX; runs.len()];
    let mut last_run: Vec<u32> = Vec::new();
    #[allow(clippy::needless_range_loop)] // `i` is also the run id stored in the link lists
    for i in 0..runs.len() {
        let r = find(parent, i as u32) as usize;
        if comp_of_root[r] == u32::MAX {
            comp_of_root[r] = accs.len() as u32;
            accs.push(Acc {
                first_run: i as u32,
                ..Acc::default()
            });
            last_run.push(i as u32);
        } else {
            let c = comp_of_root[r] as usize;
            next_run[last_run[c] as usize] = i as u32;
            last_run[c] = i as u32;
        }
        let acc = &mut accs[comp_of_root[r] as usize];
        let run = &runs[i];
        for (k, x) in (run.x0..=run.x1).enumerate() {
            let wt = weights[run.start as usize + k];
            acc.maxw = acc.maxw.max(wt);
            acc.add(x as f64, run.y as f64, wt as f64);
        }
    }
    Components { accs, next_run }
}

/// Phase 3: candidate components (absolute size and seed chroma), the image's marker scale
/// (median area, disc radius), then per candidate: drop, split into k markers, re-threshold a
/// bled run, or measure one marker (rim centroid, occlusion-aware centre when partly hidden).
fn measure_blobs(
    img: &RgbImage,
    cl: &Classifier,
    p: &Params,
    table: &RunTable,
    comps: &Components,
    area: Option<f64>,
) -> Segmentation {
    let (runs, weights, next_run) = (&table.runs, &table.weights, &comps.next_run);
    let n_components = comps.accs.len();
    let candidates: Vec<&Acc> = comps
        .accs
        .iter()
        .filter(|a| a.n >= p.area_min_px && a.n <= p.area_max_px && a.maxw as f64 >= p.seed_chroma)
        .collect();
    if candidates.len() > p.max_blobs {
        return Segmentation {
            blobs: Vec::new(),
            n_components,
            too_many: true,
            median_area: 0.0,
            few_compact: false,
        };
    }
    // The median area of compact candidates is the marker size in this image (most blobs are
    // markers), which makes the relative filters independent of lens and distance.
    let mut compact: Vec<f64> = candidates
        .iter()
        .filter(|a| {
            let (ma, mi, _) = a.shape();
            ma / mi < p.split_elong_min
        })
        .map(|a| a.n)
        .collect();
    let few_compact = compact.len() < MIN_COMPACT;
    if compact.is_empty() {
        compact = candidates.iter().map(|a| a.n).collect();
    }
    let median_area = match area {
        Some(a) => a,
        None => median(&mut compact).unwrap_or(0.0),
    };
    // How much whole markers' areas and elongations vary in this image (robust sigmas): the
    // partly-hidden tests below flag only blobs that stand out of that spread, so a looser
    // learned colour model (wider, more shading-dependent rims) does not send whole markers
    // into the (costly) occluded-disc fit. The fixed ratios stay the upper bounds.
    let elongs: Vec<f64> = candidates
        .iter()
        .map(|a| {
            let (ma, mi, _) = a.shape();
            ma / mi
        })
        .filter(|e| *e < p.split_elong_min)
        .collect();
    let (area_cut, elong_cut) = partial_cuts(&compact, median_area, &elongs, p);
    // Radius of a whole marker's half-coverage edge: sum of chroma / peak chroma is its
    // coverage-weighted area (pi r^2), taken over the blobs of about the median size.
    let whole: Vec<&Acc> = candidates
        .iter()
        .copied()
        .filter(|a| (a.n - median_area).abs() <= 0.12 * median_area && a.maxw > 0)
        .collect();
    let mut radii: Vec<f64> = whole
        .iter()
        .map(|a| (a.sw / a.maxw as f64 / std::f64::consts::PI).sqrt())
        .collect();
    let disc_radius = median(&mut radii).unwrap_or(0.0);
    // Radius and blur of the marker discs, fitted on whole markers: measured only when this
    // image holds a partly hidden one (most frames do not).
    let mut shape: Option<Option<DiscShape>> = None;

    let mut blobs = Vec::new();
    // Whole blobs' luma centres (index into `blobs`), blended in once the image's chroma
    // centroid variance is known.
    let mut lumas: Vec<(usize, LumaCentre)> = Vec::new();
    for a in candidates {
        if a.n < p.area_rel_min * median_area {
            continue;
        }
        let (major, minor, dir) = a.shape();
        let elong = major / minor;
        if a.n >= p.split_area_ratio * median_area
            && elong >= p.split_elong_min
            && a.n <= (MAX_SPLIT as f64 + 0.5) * median_area
        {
            let k = split_count(a.n, median_area, major, minor);
            let px = axis_pixels(a, dir, runs, weights, next_run);
            if let Some(parts) = split_px(&px, k, p.elong_max.min(2.0), median_area) {
                blobs.extend(parts);
                continue;
            }
        }
        if a.n > p.area_rel_max * median_area || elong > p.elong_max {
            // A run of markers bled together (blur, subsampled chroma): cut it at the lowest
            // chroma level that leaves marker-sized pieces; a streak or a red object stays one
            // piece or breaks into non-markers and is dropped.
            if a.n <= 40.0 * median_area {
                if let Some(parts) = rethreshold(a, runs, weights, next_run, median_area, p)
                    .or_else(|| split_at_necks(a, dir, runs, weights, next_run, median_area, p))
                    .or_else(|| {
                        // A short run along a bend: no level or neck separates it, and equal
                        // parts along one straight axis come out slanted. Marker-width runs of
                        // at most MAX_SPLIT markers are cut in k parts as long as each part is
                        // no more elongated than a marker may be.
                        (a.n >= p.split_area_ratio * median_area
                            && a.n <= (MAX_SPLIT as f64 + 0.5) * median_area
                            && elong >= p.split_elong_min)
                            .then(|| {
                                let k = split_count(a.n, median_area, major, minor);
                                let px = axis_pixels(a, dir, runs, weights, next_run);
                                split_px(&px, k, p.elong_max, median_area)
                            })
                            .flatten()
                    })
                {
                    blobs.extend(parts);
                }
            }
            continue;
        }
        let mut b = a.blob(false);
        if let Some((u, v, wsum)) = rim_centroid(img, cl, a, runs, next_run) {
            b.u = u;
            b.v = v;
            b.weight = wsum;
        }
        // Looks partly hidden by the fixed ratios: flagged for the stereo stage's stricter
        // checks (cheap). Stands out of this image's own spread too: the occluded-disc fit.
        b.partial = p.partial_area_ratio > 0.0
            && (a.n < p.partial_area_ratio * median_area
                || (a.n < median_area && elong > p.partial_elong_min));
        let partial = b.partial && (a.n < area_cut || (a.n < median_area && elong > elong_cut));
        // A specular glint over part of the marker: its pixels fail the colour test, so the
        // centroid (and a disc fitted to them as chroma 0) is pushed away from the glint by up
        // to 2-3 px. The marker's disc is fitted with those pixels left out instead.
        // the blob's runs, walked once for the glint check and the luma centre
        let spans = component_spans(a, runs, next_run);
        if disc_radius > 0.0 {
            if let Some(glint) = Glint::of(img, cl, &spans, [b.u, b.v], disc_radius) {
                let mut samples = disc_samples(img, cl, a, runs, next_run, DISC_PATCH_GROW);
                samples.retain(|q| !glint.covers(img, cl, q.x as usize, q.y as usize));
                if let Some((_, fit)) = fit_disc_shape(&samples, [b.u, b.v], disc_radius) {
                    if (fit.u - b.u).hypot(fit.v - b.v) < disc_radius {
                        b.u = fit.u;
                        b.v = fit.v;
                        b.refit = true;
                    }
                }
            }
        }
        if partial && disc_radius > 0.0 && !b.refit {
            let sh = *shape
                .get_or_insert_with(|| disc_shape(img, cl, &whole, runs, next_run, disc_radius));
            if let Some(sh) = sh {
                let samples = disc_samples(img, cl, a, runs, next_run, DISC_PATCH_GROW);
                if let Some([u, v]) = occlusion_aware_centre(&samples, sh, [b.u, b.v]) {
                    b.u = u;
                    b.v = v;
                    b.refit = true;
                }
            }
        }
        if !b.refit {
            let other = |x: usize, y: usize| {
                let (rr, gg, bb) = cl.px(&img.data, (y * img.width + x) * 3);
                cl.weight(rr, gg, bb) > 0
            };
            let hue = |x: usize, y: usize| {
                let (rr, gg, bb) = cl.px(&img.data, (y * img.width + x) * 3);
                cl.edge_weight(rr, gg, bb) > 0.0
            };
            if let Some(lc) = luma_centre(img, &spans, other, hue) {
                lumas.push((blobs.len(), lc));
            }
        }
        blobs.push(b);
    }
    // Inverse-variance blend of each whole blob's chroma centroid and luma centre: the luma
    // centre wins where this image's chroma centroids scatter more than its luma noise
    // (subsampled chroma), the chroma centroid where they do not (crate::centre).
    let diffs: Vec<[f64; 2]> = lumas
        .iter()
        .map(|(i, l)| [l.u - blobs[*i].u, l.v - blobs[*i].v])
        .collect();
    let vars: Vec<f64> = lumas.iter().map(|(_, l)| l.var).collect();
    if let Some(vc) = chroma_variance(&diffs, &vars) {
        for (((i, _), d), vl) in lumas.iter().zip(&diffs).zip(&vars) {
            // A luma centre far outside both estimators' spread saw something else (an
            // instrument's edge across the marker): the chroma centroid stays.
            let far = d[0] * d[0] + d[1] * d[1] > BLEND_GATE * BLEND_GATE * 2.0 * (vc + vl);
            let w = if vc + vl > 0.0 && !far {
                vc / (vc + vl)
            } else {
                0.0
            };
            blobs[*i].u += w * d[0];
            blobs[*i].v += w * d[1];
        }
    }
    blobs.sort_by(|a, b| a.v.total_cmp(&b.v).then(a.u.total_cmp(&b.u)));
    Segmentation {
        blobs,
        n_components,
        too_many: false,
        median_area,
        few_compact,
    }
}

/// Fewer compact candidate blobs than this and the learned marker area
/// (`Params::marker_area_fallback_px`) is tried as the image's marker scale too.
const MIN_COMPACT: usize = 3;

/// A blob's luma-minus-chroma difference beyond this many sigmas of the image's spread of
/// both estimators keeps the chroma centroid (a 2-D 3.5-sigma gate).
const BLEND_GATE: f64 = 3.5;

/// Robust sigmas of whole markers this many away from the median make a blob "partly hidden".
const PARTIAL_SIGMAS: f64 = 3.5;

/// The area (px) below which, and the elongation above which (for blobs below the median
/// area), a blob is tried as a partly hidden marker: [`PARTIAL_SIGMAS`] robust sigmas (1.4826
/// MAD) of this image's compact blobs beyond their median, and never looser than the fixed
/// `partial_area_ratio` / `partial_elong_min` of `p`.
fn partial_cuts(areas: &[f64], median_area: f64, elongs: &[f64], p: &Params) -> (f64, f64) {
    let spread = |v: &[f64], m: f64| {
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        1.4826 * median(&mut d).unwrap_or(0.0)
    };
    let area = (p.partial_area_ratio * median_area)
        .min(median_area - PARTIAL_SIGMAS * spread(areas, median_area));
    let mut e = elongs.to_vec();
    let elong = match median(&mut e) {
        Some(me) => p
            .partial_elong_min
            .max(me + PARTIAL_SIGMAS * spread(elongs, me)),
        None => p.partial_elong_min,
    };
    (area, elong)
}

/// The component's runs as `(y, x0, x1)`, sorted by y.
fn component_spans(a: &Acc, runs: &[Run], next_run: &[u32]) -> Vec<(usize, usize, usize)> {
    let mut spans = Vec::new();
    let mut r = a.first_run;
    while r != u32::MAX {
        let run = &runs[r as usize];
        spans.push((run.y as usize, run.x0 as usize, run.x1 as usize));
        r = next_run[r as usize];
    }
    spans
}

/// Chroma-weighted centroid over the component's bounding box grown by one pixel, counting the
/// component's own pixels and faint rim pixels (below the membership threshold), but not the
/// pixels of another component. Cutting the rim at a threshold would bias the centroid of an
/// anti-aliased disc by up to ~0.05 px depending on its sub-pixel phase.
fn rim_centroid(
    img: &RgbImage,
    cl: &Classifier,
    a: &Acc,
    runs: &[Run],
    next_run: &[u32],
) -> Option<(f64, f64, f64)> {
    let mut spans: Vec<(u32, u32, u32)> = Vec::new();
    let mut r = a.first_run;
    while r != u32::MAX {
        let run = &runs[r as usize];
        spans.push((run.y, run.x0, run.x1));
        r = next_run[r as usize];
    }
    let x0 = spans.iter().map(|s| s.1).min()?.saturating_sub(1) as usize;
    let x1 = (spans.iter().map(|s| s.2).max()? as usize + 1).min(img.width - 1);
    let y0 = spans.first()?.0.saturating_sub(1) as usize;
    let y1 = (spans.last()?.0 as usize + 1).min(img.height - 1);
    let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
    for y in y0..=y1 {
        let own: Vec<(u32, u32)> = spans
            .iter()
            .filter(|s| s.0 as usize == y)
            .map(|s| (s.1, s.2))
            .collect();
        for x in x0..=x1 {
            let i = (y * img.width + x) * 3;
            let (rr, gg, bb) = cl.px(&img.data, i);
            let mine = own.iter().any(|&(s, e)| x as u32 >= s && x as u32 <= e);
            if !mine && cl.weight(rr, gg, bb) > 0 {
                continue; // a member pixel of another component
            }
            let w = cl.edge_weight(rr, gg, bb);
            sw += w;
            su += w * x as f64;
            sv += w * y as f64;
        }
    }
    (sw > 0.0).then(|| (su / sw, sv / sw, sw))
}

/// Pixels beyond a component's bounding box that a disc fit looks at, px: the blurred edge
/// (about 3 blur widths) and the place where a hidden part would be.
const DISC_PATCH_GROW: usize = 3;

/// Hue-gated chroma samples over the component's bounding box grown by `grow` px, without the
/// member pixels of any other component (a neighbouring marker must not enter the fit).
fn disc_samples(
    img: &RgbImage,
    cl: &Classifier,
    a: &Acc,
    runs: &[Run],
    next_run: &[u32],
    grow: usize,
) -> Vec<Sample> {
    let mut spans: Vec<(usize, usize, usize)> = Vec::new();
    let mut r = a.first_run;
    while r != u32::MAX {
        let run = &runs[r as usize];
        spans.push((run.y as usize, run.x0 as usize, run.x1 as usize));
        r = next_run[r as usize];
    }
    let (Some(xmin), Some(xmax)) = (
        spans.iter().map(|s| s.1).min(),
        spans.iter().map(|s| s.2).max(),
    ) else {
        return Vec::new();
    };
    let (ymin, ymax) = (spans[0].0, spans[spans.len() - 1].0);
    let x0 = xmin.saturating_sub(grow);
    let x1 = (xmax + grow).min(img.width - 1);
    let y0 = ymin.saturating_sub(grow);
    let y1 = (ymax + grow).min(img.height - 1);
    let bw = x1 - x0 + 1;
    let mut own = vec![false; bw * (y1 - y0 + 1)];
    for &(y, s, e) in &spans {
        own[(y - y0) * bw + s - x0..=(y - y0) * bw + e - x0].fill(true);
    }
    let mut out = Vec::with_capacity(own.len());
    for y in y0..=y1 {
        for x in x0..=x1 {
            let i = (y * img.width + x) * 3;
            let (rr, gg, bb) = cl.px(&img.data, i);
            if !own[(y - y0) * bw + x - x0] && cl.weight(rr, gg, bb) > 0 {
                continue;
            }
            out.push(Sample {
                x: x as f64,
                y: y as f64,
                g: cl.gated_chroma(rr, gg, bb),
            });
        }
    }
    out
}

/// Luma (0..255, Rec. 601) of a pixel under the classifier's gains.
#[inline]
fn luma_at(img: &RgbImage, cl: &Classifier, x: usize, y: usize) -> f64 {
    let (r, g, b) = cl.px(&img.data, (y * img.width + x) * 3);
    crate::centre::luma_rgb(r, g, b)
}

/// A glint pixel is brighter (luma) than the blob's own pixels by at least this many DN.
const GLINT_LUMA_DN: f64 = 40.0;
/// Glint pixels inside a marker's disc needed to call it glinted.
const GLINT_MIN_PX: usize = 2;

/// A specular glint over a marker: pixels that fail the colour test, carry little chroma and
/// are brighter than the marker's own pixels (a dark instrument's edge is not one).
struct Glint {
    /// Luma above which an uncoloured pixel is the glint's.
    level: f64,
}

impl Glint {
    /// The glint of the blob of runs `spans` `(y, x0, x1)` (centre `c`, the markers' disc
    /// radius `r` px), if at least `GLINT_MIN_PX` such pixels lie inside its disc.
    fn of(
        img: &RgbImage,
        cl: &Classifier,
        spans: &[(usize, usize, usize)],
        c: [f64; 2],
        r: f64,
    ) -> Option<Glint> {
        let (mut sum, mut n) = (0.0, 0usize);
        for &(y, x0, x1) in spans {
            for x in x0..=x1 {
                sum += luma_at(img, cl, x, y);
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        let g = Glint {
            level: sum / n as f64 + GLINT_LUMA_DN,
        };
        let ri = r - 0.5;
        let (x0, x1) = (
            (c[0] - ri).floor().max(0.0) as usize,
            (c[0] + ri).ceil() as usize,
        );
        let (y0, y1) = (
            (c[1] - ri).floor().max(0.0) as usize,
            (c[1] + ri).ceil() as usize,
        );
        let mut count = 0;
        for y in y0..=y1.min(img.height - 1) {
            for x in x0..=x1.min(img.width - 1) {
                let inside = (x as f64 - c[0]).hypot(y as f64 - c[1]) <= ri;
                if inside && g.covers(img, cl, x, y) {
                    count += 1;
                }
            }
        }
        (count >= GLINT_MIN_PX).then_some(g)
    }

    /// Pixel `(x, y)` is not a marker pixel, has less than the floor's chroma and is bright.
    fn covers(&self, img: &RgbImage, cl: &Classifier, x: usize, y: usize) -> bool {
        let (r, g, b) = cl.px(&img.data, (y * img.width + x) * 3);
        let c = r.max(g).max(b) as f64 - r.min(g).min(b) as f64;
        cl.weight(r, g, b) == 0 && c < cl.chroma_min as f64 && luma_at(img, cl, x, y) >= self.level
    }
}

/// Median radius and blur of up to seven whole markers' fitted discs.
fn disc_shape(
    img: &RgbImage,
    cl: &Classifier,
    whole: &[&Acc],
    runs: &[Run],
    next_run: &[u32],
    radius0: f64,
) -> Option<DiscShape> {
    let (mut radii, mut blurs) = (Vec::new(), Vec::new());
    for a in whole.iter().take(7) {
        let samples = disc_samples(img, cl, a, runs, next_run, DISC_PATCH_GROW);
        if let Some((sh, _)) = fit_disc_shape(&samples, [a.swx / a.sw, a.swy / a.sw], radius0) {
            radii.push(sh.radius);
            blurs.push(sh.blur);
        }
    }
    Some(DiscShape {
        radius: median(&mut radii)?,
        blur: median(&mut blurs)?,
    })
}

/// Where two parts of a split meet, the chroma peak profile must dip below this fraction of
/// the lower of the parts' peaks, or the width profile narrow below [`SPLIT_NECK`] of the
/// narrower part's width at its centre (see [`split_once`]).
const SPLIT_DIP: f64 = 0.9;
/// See [`SPLIT_DIP`].
const SPLIT_NECK: f64 = 0.85;
/// Parts whose centres are at least this many median marker diameters apart are taken as two
/// markers even with neither a dip nor a neck between them (discs overlapping so far that
/// their blob has no waist): one marker of the median area cut in two has its halves about
/// half its length apart, under 0.9 diameters up to the most elongated single marker
/// (`elong_max` 3). Overlapping discs in gtkit's randomised `merges` case sat 1.4 diameters
/// apart; wrong cuts of touching runs on the blind renderer's validation set 0.55-1.0.
const SPLIT_APART: f64 = 1.2;

/// Most markers one merged blob is split into (a strong bend seen foreshortened runs three
/// or four neighbours together).
pub const MAX_SPLIT: usize = 8;

/// How many touching markers a merged blob of `area` px holds, given the image's median marker
/// area and the blob's principal standard deviations (px).
///
/// The area says it best (touching discs overlap little); where it is ambiguous (fraction
/// near one half) the length decides: k discs of radius r in a row, d apart, have a major
/// variance of d^2 (k^2 - 1) / 12 + r^2 / 4, taken at d = 2r (touching).
pub fn split_count(area: f64, median_area: f64, major: f64, minor: f64) -> usize {
    let ka = area / median_area.max(1e-9);
    let mut k = ka.round();
    // The length with the blob's own width: a disc's minor std is r / 2, so touching discs
    // (d = 2r = 4 minor) in a row have a major variance of d^2 (k^2 - 1) / 12 + minor^2.
    let d = 4.0 * minor;
    let kl = (12.0 * (major * major - minor * minor).max(0.0) / (d * d) + 1.0).sqrt();
    let frac = ka - ka.floor();
    if (ka - kl).abs() >= 1.5 {
        // Markers larger than the image's median (nearer the camera, or bigger): the area
        // overcounts, the length does not.
        k = kl.round();
    } else if (0.3..0.7).contains(&frac) {
        k = if kl >= ka { ka.ceil() } else { ka.floor() };
    }
    (k as usize).clamp(2, MAX_SPLIT)
}

/// The pixels of component `a` as `(x, y, weight, t)`, `t` px along the unit axis `dir` from
/// the component's centroid (the 1-D coordinate both splitters work in).
fn axis_pixels(
    a: &Acc,
    dir: [f64; 2],
    runs: &[Run],
    weights: &[u16],
    next_run: &[u32],
) -> Vec<(f64, f64, f64, f64)> {
    let (cx, cy) = (a.sx / a.n, a.sy / a.n);
    let mut px: Vec<(f64, f64, f64, f64)> = Vec::with_capacity(a.n as usize);
    let mut r = a.first_run;
    while r != u32::MAX {
        let run = &runs[r as usize];
        for (j, x) in (run.x0..=run.x1).enumerate() {
            let (xf, yf) = (x as f64, run.y as f64);
            let t = (xf - cx) * dir[0] + (yf - cy) * dir[1];
            px.push((xf, yf, weights[run.start as usize + j] as f64, t));
        }
        r = next_run[r as usize];
    }
    px
}

/// Split a component into `k` markers by weighted k-means of its pixels' projections on the
/// major axis (Lloyd's algorithm in one dimension, started from k equal slices of the extent:
/// converges in a few iterations on touching discs in a row), given its member pixels
/// `(x, y, weight, t)`, `t` their projection on the major axis ([`axis_pixels`]). `None` when
/// a part does not look like one marker (a streak, the edge of a red object).
///
/// Where two parts of a `k`-split meet with no sign of a marker boundary between them (the
/// blob holds fewer markers than `k`, see [`split_once`]), `k - 1` parts are tried, down to 2.
fn split_px(
    px: &[(f64, f64, f64, f64)],
    k: usize,
    max_part_elong: f64,
    median_area: f64,
) -> Option<Vec<Blob>> {
    // parts this far apart along the axis are two markers even without a dip or a neck
    // (heavily overlapping discs), px
    let apart_px = SPLIT_APART * 2.0 * (median_area.max(0.0) / std::f64::consts::PI).sqrt();
    let mut k = k;
    loop {
        match split_once(px, k, max_part_elong, apart_px) {
            Ok(blobs) => return Some(blobs),
            Err(Split::Collapsed) if k > 2 => k -= 1,
            Err(_) => return None,
        }
    }
}

/// Why a split was not taken.
enum Split {
    /// Two neighbouring parts meet with neither a chroma dip nor a neck between them, and
    /// less than `apart_px` apart.
    Collapsed,
    /// A part does not look like one marker, or the pixels do not make `k` parts.
    Unlike,
}

/// One k-means split of [`split_px`] (no retry).
fn split_once(
    px: &[(f64, f64, f64, f64)],
    k: usize,
    max_part_elong: f64,
    apart_px: f64,
) -> Result<Vec<Blob>, Split> {
    let (tmin, tmax) = px
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
            (lo.min(q.3), hi.max(q.3))
        });
    if tmax.partial_cmp(&tmin) != Some(std::cmp::Ordering::Greater) || k < 2 {
        return Err(Split::Unlike);
    }
    let mut centres: Vec<f64> = (0..k)
        .map(|i| tmin + (tmax - tmin) * (i as f64 + 0.5) / k as f64)
        .collect();
    let nearest = |c: &[f64], t: f64| {
        let mut best = 0;
        for (i, ci) in c.iter().enumerate() {
            if (t - ci).abs() < (t - c[best]).abs() {
                best = i;
            }
        }
        best
    };
    for _ in 0..30 {
        let mut s = vec![0.0; k];
        let mut w = vec![0.0; k];
        for &(_, _, wt, t) in px {
            let i = nearest(&centres, t);
            s[i] += wt * t;
            w[i] += wt;
        }
        if w.contains(&0.0) {
            return Err(Split::Unlike);
        }
        let next: Vec<f64> = s.iter().zip(&w).map(|(a, b)| a / b).collect();
        let moved = next
            .iter()
            .zip(&centres)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        centres = next;
        if moved < 1e-9 {
            break;
        }
    }
    let mut parts = vec![Acc::default(); k];
    for &(x, y, wt, t) in px {
        parts[nearest(&centres, t)].add(x, y, wt);
    }
    let mut blobs: Vec<Blob> = parts.iter().map(|p| p.blob(true)).collect();
    // Centroids from each part's core above the saddle(s) it shares with its neighbours: the
    // colour bleeding across a touching boundary (blur, subsampled chroma) is cut off
    // symmetrically, where slab centroids would be pulled towards the neighbour.
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| centres[a].total_cmp(&centres[b]));
    let nb = ((tmax - tmin).ceil() as usize + 1).max(1);
    let mut prof = vec![0.0f64; nb];
    for &(_, _, wt, t) in px {
        let b = ((t - tmin) as usize).min(nb - 1);
        prof[b] = prof[b].max(wt);
    }
    let bin = |t: f64| ((t - tmin).max(0.0) as usize).min(nb - 1);
    let mut level = vec![0.0f64; k];
    for w2 in order.windows(2) {
        let (a, b) = (w2[0], w2[1]);
        let (lo, hi) = (bin(centres[a]), bin(centres[b]));
        let saddle = prof[lo..=hi.max(lo)]
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        if saddle.is_finite() {
            level[a] = level[a].max(saddle);
            level[b] = level[b].max(saddle);
        }
    }
    // Where two neighbouring parts meet there is a dip in the chroma peak profile or a neck in
    // the width profile: touching discs have one or both (blurred, their chroma dips between
    // them; flat, they stay at full chroma but narrow), and discs overlapping so far that
    // neither is left are about a marker apart (`apart_px`). One marker cut in two has none of
    // these: its middle is its widest and brightest part, its halves half its length apart.
    // On an elongated, bright marker of a hard blind set the 2-way cut of one marker left its
    // parts' centroids 1-1.3 px apart, and the chain took both.
    let mut width = vec![0.0f64; nb];
    for &(_, _, _, t) in px {
        width[bin(t)] += 1.0;
    }
    let width: Vec<f64> = (0..nb)
        .map(|i| (width[i.saturating_sub(1)] + 2.0 * width[i] + width[(i + 1).min(nb - 1)]) / 4.0)
        .collect();
    let near_max = |v: &[f64], i: usize| {
        v[i.saturating_sub(1)..=(i + 1).min(nb - 1)]
            .iter()
            .copied()
            .fold(0.0, f64::max)
    };
    for w2 in order.windows(2) {
        let (lo, hi) = (bin(centres[w2[0]]), bin(centres[w2[1]]));
        if hi <= lo + 1 {
            return Err(Split::Collapsed);
        }
        let low = |v: &[f64]| v[lo + 1..hi].iter().copied().fold(f64::INFINITY, f64::min);
        let dip = low(&prof) < SPLIT_DIP * near_max(&prof, lo).min(near_max(&prof, hi));
        let neck = low(&width) < SPLIT_NECK * width[lo].min(width[hi]);
        let apart = centres[w2[1]] - centres[w2[0]] >= apart_px;
        if !(dip || neck || apart) {
            return Err(Split::Collapsed);
        }
    }
    let mut core = vec![(0.0f64, 0.0f64, 0.0f64); k];
    for &(x, y, wt, t) in px {
        let i = nearest(&centres, t);
        let w = wt - level[i];
        if w > 0.0 {
            core[i].0 += w;
            core[i].1 += w * x;
            core[i].2 += w * y;
        }
    }
    for (b, c) in blobs.iter_mut().zip(&core) {
        if c.0 > 0.0 {
            b.u = c.1 / c.0;
            b.v = c.2 / c.0;
        }
    }
    // Each part must look like one marker, not a piece of a streak.
    let compact = |b: &Blob| b.area >= 3.0 && b.major / b.minor <= max_part_elong;
    if blobs.iter().all(compact) {
        Ok(blobs)
    } else {
        Err(Split::Unlike)
    }
}

/// Split a run of touching or overlapping markers of any sizes at the necks of its width
/// profile along the major axis: discs in a row are widest at their centres and narrowest
/// where they touch, whatever their colour (overlapping discs leave no chroma saddle for
/// [`rethreshold`] to cut). A neck is a local minimum of the (1-px binned, [1 2 1]-smoothed)
/// member count below 0.7 of the lower of the two widest bins on either side up to the next
/// neck. `None` unless every part looks like one marker (compact, at least `area_rel_min` and
/// at most `area_rel_max` of the median area).
fn split_at_necks(
    a: &Acc,
    dir: [f64; 2],
    runs: &[Run],
    weights: &[u16],
    next_run: &[u32],
    median_area: f64,
    p: &Params,
) -> Option<Vec<Blob>> {
    let px = axis_pixels(a, dir, runs, weights, next_run);
    let tmin = px.iter().map(|q| q.3).fold(f64::INFINITY, f64::min);
    let tmax = px.iter().map(|q| q.3).fold(f64::NEG_INFINITY, f64::max);
    if tmax.partial_cmp(&tmin) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let nb = (tmax - tmin).floor() as usize + 1;
    if nb < 5 {
        return None;
    }
    let bin = |t: f64| ((t - tmin) as usize).min(nb - 1);
    let mut count = vec![0.0f64; nb];
    for q in &px {
        count[bin(q.3)] += 1.0;
    }
    let width: Vec<f64> = (0..nb)
        .map(|i| {
            let l = if i > 0 { count[i - 1] } else { 0.0 };
            let r = if i + 1 < nb { count[i + 1] } else { 0.0 };
            0.25 * l + 0.5 * count[i] + 0.25 * r
        })
        .collect();
    // Candidate necks: strict local minima (plateaus take their first bin).
    let mins: Vec<usize> = (1..nb - 1)
        .filter(|&i| width[i] < width[i - 1] && width[i] <= width[i + 1])
        .collect();
    let mut cuts: Vec<usize> = Vec::new();
    for (j, &m) in mins.iter().enumerate() {
        let lo = cuts.last().map_or(0, |&c| c);
        let hi = mins.get(j + 1).copied().unwrap_or(nb - 1);
        let left = width[lo..m].iter().copied().fold(0.0, f64::max);
        let right = width[m + 1..=hi].iter().copied().fold(0.0, f64::max);
        if width[m] < 0.7 * left.min(right) {
            cuts.push(m);
        }
    }
    if cuts.is_empty() {
        return None;
    }
    let k = cuts.len() + 1;
    let part_of = |t: f64| cuts.iter().filter(|&&c| bin(t) >= c).count();
    let mut parts = vec![Acc::default(); k];
    let mut part_px: Vec<Vec<(f64, f64, f64, f64)>> = vec![Vec::new(); k];
    for &(x, y, wt, t) in &px {
        let i = part_of(t);
        parts[i].add(x, y, wt);
        part_px[i].push((x, y, wt, t));
    }
    let max_elong = p.elong_max.min(2.0);
    let sized =
        |n: f64| n >= (p.area_rel_min * median_area).max(3.0) && n <= p.area_rel_max * median_area;
    let mut out = Vec::new();
    for (q, qpx) in parts.iter().zip(&mut part_px) {
        let (ma, mi, d) = q.shape();
        if sized(q.n) && ma / mi <= max_elong {
            out.push(q.blob(true));
            continue;
        }
        // A part still holding touching markers with no neck between them (overlapping
        // discs of one size): k equal parts along its own axis, k from its size and length.
        if ma / mi < p.split_elong_min || q.n < p.split_area_ratio * median_area {
            return None;
        }
        let (qx, qy) = (q.sx / q.n, q.sy / q.n);
        for e in qpx.iter_mut() {
            e.3 = (e.0 - qx) * d[0] + (e.1 - qy) * d[1];
        }
        let sub = split_px(
            qpx,
            split_count(q.n, median_area, ma, mi),
            max_elong,
            median_area,
        )?;
        if !sub.iter().all(|b| sized(b.area)) {
            return None;
        }
        out.extend(sub);
    }
    // A straight cut at a neck, or equal parts, gives a small disc some of its large
    // neighbour's pixels: reassign every pixel to the disc it is deepest in (distance over
    // radius, radius from the part's area), then re-measure.
    let mut disc: Vec<(f64, f64, f64)> = out
        .iter()
        .map(|b| (b.u, b.v, (b.area / std::f64::consts::PI).sqrt().max(0.5)))
        .collect();
    let mut accs = vec![Acc::default(); disc.len()];
    for _ in 0..3 {
        accs = vec![Acc::default(); disc.len()];
        for &(x, y, wt, _) in &px {
            let i = (0..disc.len())
                .min_by(|&i, &j| {
                    let f =
                        |c: &(f64, f64, f64)| ((x - c.0).powi(2) + (y - c.1).powi(2)).sqrt() / c.2;
                    f(&disc[i]).total_cmp(&f(&disc[j]))
                })
                .unwrap();
            accs[i].add(x, y, wt);
        }
        if accs.iter().any(|q| q.n == 0.0) {
            return Some(out);
        }
        disc = accs
            .iter()
            .map(|q| {
                (
                    q.swx / q.sw,
                    q.swy / q.sw,
                    (q.n / std::f64::consts::PI).sqrt().max(0.5),
                )
            })
            .collect();
    }
    let refined: Vec<Blob> = accs.iter().map(|q| q.blob(true)).collect();
    Some(if refined.iter().all(|b| sized(b.area)) {
        refined
    } else {
        out
    })
}

/// Split a merged run of markers by raising the chroma threshold step by step (x1.15) until
/// the component breaks into pieces that each look like one marker (a threshold
/// decomposition, as in MSER or a watershed by flooding). Each piece's centre is the centroid
/// of its chroma above the cutting level, which is symmetric about a marker's centre. `None`
/// when no level gives at least two marker-like pieces covering most of the component's
/// weight.
fn rethreshold(
    a: &Acc,
    runs: &[Run],
    weights: &[u16],
    next_run: &[u32],
    median_area: f64,
    p: &Params,
) -> Option<Vec<Blob>> {
    let mut px: Vec<(u32, u32, u16)> = Vec::with_capacity(a.n as usize);
    let mut r = a.first_run;
    while r != u32::MAX {
        let run = &runs[r as usize];
        for (j, x) in (run.x0..=run.x1).enumerate() {
            px.push((x, run.y, weights[run.start as usize + j]));
        }
        r = next_run[r as usize];
    }
    let x0 = px.iter().map(|q| q.0).min()?;
    let x1 = px.iter().map(|q| q.0).max()?;
    let y0 = px.iter().map(|q| q.1).min()?;
    let y1 = px.iter().map(|q| q.1).max()?;
    let (bw, bh) = ((x1 - x0 + 1) as usize, (y1 - y0 + 1) as usize);
    let mut grid = vec![0u16; bw * bh];
    for &(x, y, w) in &px {
        grid[(y - y0) as usize * bw + (x - x0) as usize] = w;
    }
    let total: f64 = px.iter().map(|q| q.2 as f64).sum();
    let peak = a.maxw as f64;
    let mut t = p.chroma_min.max(1.0) * 1.15;
    let mut label = vec![0u32; bw * bh];
    let mut stack = Vec::new();
    while t < 0.9 * peak {
        label.fill(0);
        let mut pieces: Vec<Acc> = Vec::new();
        let mut cores: Vec<(f64, f64, f64)> = Vec::new();
        for start in 0..bw * bh {
            if (grid[start] as f64) < t || label[start] != 0 {
                continue;
            }
            let id = pieces.len() as u32 + 1;
            label[start] = id;
            stack.push(start);
            let mut acc = Acc::default();
            let mut core = (0.0, 0.0, 0.0);
            while let Some(i) = stack.pop() {
                let (xx, yy) = ((i % bw) as i64, (i / bw) as i64);
                let w = grid[i] as f64;
                let (fx, fy) = ((x0 as i64 + xx) as f64, (y0 as i64 + yy) as f64);
                acc.add(fx, fy, w);
                core.0 += w - t;
                core.1 += (w - t) * fx;
                core.2 += (w - t) * fy;
                for dy in -1..=1i64 {
                    for dx in -1..=1i64 {
                        let (nx, ny) = (xx + dx, yy + dy);
                        if nx < 0 || ny < 0 || nx >= bw as i64 || ny >= bh as i64 {
                            continue;
                        }
                        let j = ny as usize * bw + nx as usize;
                        if grid[j] as f64 >= t && label[j] == 0 {
                            label[j] = id;
                            stack.push(j);
                        }
                    }
                }
            }
            pieces.push(acc);
            cores.push(core);
        }
        // Specks at the cut level are not pieces; marker-sized ones are.
        let big: Vec<usize> = (0..pieces.len())
            .filter(|&i| pieces[i].n >= (0.15 * median_area).max(3.0))
            .collect();
        // A piece larger than a marker of this image must be round to count as one marker
        // (a larger or nearer marker of the run), as a lone blob may be up to
        // `area_rel_max` times the median when compact; two markers still joined are not.
        let marker_like = |acc: &Acc| {
            let (ma, mi, _) = acc.shape();
            let e = ma / mi;
            e <= p.elong_max.min(2.0)
                && (acc.n <= 1.6 * median_area
                    || (acc.n <= p.area_rel_max * median_area && e < p.split_elong_min))
        };
        if big.len() >= 2 && big.iter().all(|&i| marker_like(&pieces[i])) {
            let covered: f64 = big.iter().map(|&i| pieces[i].sw).sum();
            if covered < 0.3 * total {
                return None;
            }
            return Some(
                big.iter()
                    .map(|&i| {
                        let mut b = pieces[i].blob(true);
                        let c = cores[i];
                        if c.0 > 0.0 {
                            b.u = c.1 / c.0;
                            b.v = c.2 / c.0;
                        }
                        b
                    })
                    .collect(),
            );
        }
        t *= 1.15;
    }
    None
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Area of pixel `(x, y)` covered by the disc at `(cu, cv)` of `radius` px, by `ss` x `ss`
    /// supersampling (0..1).
    pub fn disc_coverage(x: f64, y: f64, cu: f64, cv: f64, radius: f64, ss: usize) -> f64 {
        let mut cov = 0.0;
        for sy in 0..ss {
            for sx in 0..ss {
                let px = x - 0.5 + (sx as f64 + 0.5) / ss as f64;
                let py = y - 0.5 + (sy as f64 + 0.5) / ss as f64;
                if (px - cu).powi(2) + (py - cv).powi(2) <= radius * radius {
                    cov += 1.0;
                }
            }
        }
        cov / (ss * ss) as f64
    }

    /// Draw an anti-aliased disc (area coverage by 8x8 supersampling) blended over the image.
    pub fn draw_disc(img: &mut RgbImage, cu: f64, cv: f64, radius: f64, rgb: [u8; 3]) {
        let (w, h) = (img.width as i64, img.height as i64);
        let (x0, x1) = (
            (cu - radius - 1.0).floor() as i64,
            (cu + radius + 1.0).ceil() as i64,
        );
        let (y0, y1) = (
            (cv - radius - 1.0).floor() as i64,
            (cv + radius + 1.0).ceil() as i64,
        );
        for y in y0.max(0)..=y1.min(h - 1) {
            for x in x0.max(0)..=x1.min(w - 1) {
                let cov = disc_coverage(x as f64, y as f64, cu, cv, radius, 8);
                if cov > 0.0 {
                    let i = ((y * w + x) * 3) as usize;
                    for (px, &fg) in img.data.to_mut()[i..i + 3].iter_mut().zip(rgb.iter()) {
                        let bg = *px as f64;
                        *px = (bg + cov * (fg as f64 - bg)).round() as u8;
                    }
                }
            }
        }
    }

    pub const RED: [u8; 3] = [200, 30, 35];
    pub const GREY: [u8; 3] = [110, 110, 110];

    #[test]
    fn row_flags_never_miss_a_pixel_of_enough_chroma() {
        // Pseudo-random rows (xorshift) of every length up to 40 pixels and several thresholds.
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 24) as u8
        };
        for len in 0..40usize {
            for cmin in [1u8, 12, 40, 90, 255] {
                let row: Vec<u8> = (0..len * 3).map(|_| next() / 2 + 64).collect();
                let mut flags = vec![7u8; len * 3];
                let any = flag_row(&row, cmin, &mut flags);
                assert!(!any || flags.iter().any(|&f| f != 0));
                for k in 0..len {
                    let px = &row[3 * k..3 * k + 3];
                    let c = px.iter().max().unwrap() - px.iter().min().unwrap();
                    if c >= cmin {
                        assert!(
                            any && flags[3 * k] | flags[3 * k + 1] != 0,
                            "len {len} px {k}"
                        );
                    }
                }
            }
        }
    }

    /// The blob nearest to a point.
    fn nearest_blob(seg: &Segmentation, u: f64, v: f64) -> Blob {
        *seg.blobs
            .iter()
            .min_by(|a, b| {
                let da = (a.u - u).powi(2) + (a.v - v).powi(2);
                let db = (b.u - u).powi(2) + (b.v - v).powi(2);
                da.total_cmp(&db)
            })
            .unwrap()
    }

    /// Twelve discs in a row at pseudo-random sub-pixel phases (the markers of one image).
    fn row_of_discs() -> Vec<(f64, f64)> {
        (0..12)
            .map(|k| {
                let f = k as f64;
                (
                    14.0 + 12.0 * f + (0.37 * f * f).fract(),
                    20.0 + (0.61 * f + 0.2).fract(),
                )
            })
            .collect()
    }

    #[test]
    fn centres_of_discs_with_subsampled_chroma_follow_the_luma_edge() {
        // JPEG 4:2:0: the chroma centroid alone is off by up to ~0.1 px with the phase of the
        // 2x2 chroma grid; the blend takes the full-resolution luma edge.
        let centres = row_of_discs();
        let img = crate::centre::tests::discs_image(
            160,
            40,
            &centres,
            3.3,
            [200.0, 35.0, 40.0],
            [130.0; 3],
            true,
        );
        let seg = segment(&img, &Params::default());
        assert_eq!(seg.blobs.len(), centres.len());
        for &(cu, cv) in &centres {
            let b = nearest_blob(&seg, cu, cv);
            assert!(
                (b.u - cu).abs() < 0.04 && (b.v - cv).abs() < 0.04,
                "{b:?} vs ({cu}, {cv})"
            );
        }
    }

    #[test]
    fn centres_of_low_luma_contrast_discs_with_full_chroma_keep_the_chroma_centroid() {
        // A green-like marker barely darker than the background in luma, chroma at full
        // resolution: the luma centres scatter with the noise, the blend keeps chroma.
        let centres = row_of_discs();
        let mut img = crate::centre::tests::discs_image(
            160,
            40,
            &centres,
            3.3,
            [40.0, 170.0, 35.0],
            [128.0; 3],
            false,
        );
        // Deterministic pseudo-random noise of +-6 DN.
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        for px in img.data.to_mut().iter_mut() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            *px = (*px as i32 + (s % 13) as i32 - 6).clamp(0, 255) as u8;
        }
        let p = Params {
            hue_centre: 60.0,
            ..Params::default()
        };
        let seg = segment(&img, &p);
        assert_eq!(seg.blobs.len(), centres.len());
        let worst = centres
            .iter()
            .map(|&(cu, cv)| {
                let b = nearest_blob(&seg, cu, cv);
                (b.u - cu).abs().max((b.v - cv).abs())
            })
            .fold(0.0, f64::max);
        assert!(worst < 0.08, "worst {worst}");
    }

    #[test]
    fn centroid_of_disc_is_subpixel_accurate() {
        let p = Params::default();
        for (k, &(cu, cv)) in [(40.3, 30.7), (71.55, 12.25), (15.0, 50.0), (90.81, 44.13)]
            .iter()
            .enumerate()
        {
            let mut img = RgbImage::filled(120, 64, GREY);
            draw_disc(&mut img, cu, cv, 3.5, RED);
            let seg = segment(&img, &p);
            assert_eq!(seg.blobs.len(), 1, "case {k}");
            let b = seg.blobs[0];
            // The test disc itself (8x8 supersampled coverage, 8-bit rounding) is exact to ~0.015 px.
            assert!(
                (b.u - cu).abs() < 0.02 && (b.v - cv).abs() < 0.02,
                "case {k}: {b:?}"
            );
            assert!(
                (b.area - std::f64::consts::PI * 3.5 * 3.5).abs() < 12.0,
                "{b:?}"
            );
        }
    }

    #[test]
    fn hue_wraps_around_zero() {
        let p = Params::default();
        let mut img = RgbImage::filled(80, 40, GREY);
        draw_disc(&mut img, 20.0, 20.0, 4.0, [200, 30, 60]); // hue ~ 176: magenta side of red
        draw_disc(&mut img, 60.0, 20.0, 4.0, [200, 55, 30]); // hue ~ 4: orange side of red
        let seg = segment(&img, &p);
        assert_eq!(seg.blobs.len(), 2);
        // Green and blue discs are not markers.
        let mut img = RgbImage::filled(80, 40, GREY);
        draw_disc(&mut img, 20.0, 20.0, 4.0, [30, 200, 30]);
        draw_disc(&mut img, 60.0, 20.0, 4.0, [30, 30, 200]);
        assert!(segment(&img, &p).blobs.is_empty());
    }

    #[test]
    fn a_partly_occluded_marker_keeps_its_true_centre() {
        let p = Params::default();
        let mut img = RgbImage::filled(120, 40, GREY);
        for k in 0..8 {
            draw_disc(&mut img, 8.0 + 12.0 * k as f64, 10.0, 3.4, RED);
        }
        draw_disc(&mut img, 60.3, 30.2, 3.4, RED);
        // A grey occluder cuts the right third of the last disc.
        for y in 20..40 {
            for x in 62..70 {
                let i = (y * 120 + x) * 3;
                img.data.to_mut()[i..i + 3].copy_from_slice(&GREY);
            }
        }
        let seg = segment(&img, &p);
        let b = seg.blobs.iter().find(|b| b.v > 20.0).unwrap();
        // Its centroid sits ~0.7 px left of the centre; the rim fit brings it within ~0.1 px.
        assert!(
            (b.u - 60.3).abs() < 0.12 && (b.v - 30.2).abs() < 0.12,
            "{b:?}"
        );
    }

    #[test]
    fn a_run_of_touching_markers_of_unequal_size_is_split_at_its_necks() {
        // Two ordinary markers around three larger, overlapping ones (a strong bend towards
        // the camera): one component of about nine median areas, no chroma saddle between the
        // overlapping discs, so only the width profile (and then equal parts) can cut it.
        let p = Params::default();
        let mut img = RgbImage::filled(200, 80, GREY);
        for k in 0..8 {
            draw_disc(&mut img, 12.0 + 22.0 * k as f64, 12.0, 3.4, RED);
        }
        let centres = [
            (30.0, 3.4),
            (38.6, 5.2),
            (48.9, 5.2),
            (59.2, 5.2),
            (67.8, 3.4),
        ];
        for &(u, r) in &centres {
            draw_disc(&mut img, u, 50.0, r, RED);
        }
        let seg = segment(&img, &p);
        let mut run: Vec<_> = seg.blobs.iter().filter(|b| b.v > 30.0).collect();
        run.sort_by(|a, b| a.u.total_cmp(&b.u));
        assert_eq!(run.len(), 5, "{run:?}");
        for (b, &(u, _)) in run.iter().zip(&centres) {
            assert!(b.split, "{b:?}");
            assert!(
                (b.u - u).abs() < 0.8 && (b.v - 50.0).abs() < 0.5,
                "{b:?} vs {u}"
            );
        }
    }

    #[test]
    fn the_partly_hidden_cuts_follow_the_images_own_spread() {
        let p = Params::default();
        // Markers of one size: the fixed ratios decide.
        let same = vec![40.0; 20];
        let (a, e) = partial_cuts(&same, 40.0, &[1.05; 20], &p);
        assert!((a - p.partial_area_ratio * 40.0).abs() < 1e-9);
        assert!((e - p.partial_elong_min).abs() < 1e-9);
        // Per-marker paint spreads the areas (24..56 px) and elongations: only blobs standing
        // out of that spread are tried, never more than the fixed ratios would try.
        let spread: Vec<f64> = (0..20).map(|i| 24.0 + 32.0 * i as f64 / 19.0).collect();
        let elong: Vec<f64> = (0..20).map(|i| 1.0 + 0.15 * i as f64 / 19.0).collect();
        let (a, e) = partial_cuts(&spread, 40.0, &elong, &p);
        assert!(a < 24.0, "{a}");
        assert!(e > p.partial_elong_min, "{e}");
    }

    #[test]
    fn runs_of_touching_markers_with_no_single_one_are_split_at_the_learned_marker_area() {
        // Every marker is in a run of eight that barely touch (blur bleeds chroma into the
        // gaps): no compact blob is left to measure the markers' size, and the runs' own
        // median area makes each run one marker. With the area a colour model learned on
        // cleaner frames they are cut into their markers.
        let mut img = RgbImage::filled(220, 90, GREY);
        let mut centres = Vec::new();
        for row in 0..3 {
            for k in 0..8 {
                let (u, v) = (
                    15.0 + 6.1 * k as f64 + 40.0 * row as f64,
                    15.0 + 28.0 * row as f64,
                );
                draw_disc(&mut img, u, v, 3.0, RED);
                centres.push((u, v));
            }
        }
        let own = segment(&img, &Params::default());
        assert!(own.few_compact, "{own:?}");
        assert!(own.blobs.len() < 12, "{:?}", own.blobs);
        let p = Params {
            marker_area_fallback_px: std::f64::consts::PI * 9.0,
            ..Params::default()
        };
        let seg = segment(&img, &p);
        assert_eq!(seg.blobs.len(), 24, "{:?}", seg.blobs);
        for &(u, v) in &centres {
            let d = seg
                .blobs
                .iter()
                .map(|b| (b.u - u).hypot(b.v - v))
                .fold(f64::INFINITY, f64::min);
            assert!(d < 0.5, "marker at ({u}, {v}): nearest blob {d:.2} px away");
        }
        // Where the image has markers of its own to measure, the learned area is not used.
        let single = median_row(120, 60);
        assert!(!segment(&single, &p).few_compact);
    }

    #[test]
    fn two_touching_markers_are_split_into_two_centroids() {
        let p = Params::default();
        let mut img = RgbImage::filled(100, 60, GREY);
        // Plenty of ordinary markers set the median area.
        for k in 0..6 {
            draw_disc(&mut img, 10.0 + 12.0 * k as f64, 10.0, 3.5, RED);
        }
        draw_disc(&mut img, 40.0, 40.0, 3.5, RED);
        draw_disc(&mut img, 46.6, 41.0, 3.5, RED);
        let seg = segment(&img, &p);
        let split: Vec<_> = seg.blobs.iter().filter(|b| b.split).collect();
        assert_eq!(split.len(), 2, "{:?}", seg.blobs);
        let (a, b) = if split[0].u < split[1].u {
            (split[0], split[1])
        } else {
            (split[1], split[0])
        };
        assert!(
            (a.u - 40.0).abs() < 0.6 && (a.v - 40.0).abs() < 0.6,
            "{a:?}"
        );
        assert!(
            (b.u - 46.6).abs() < 0.6 && (b.v - 41.0).abs() < 0.6,
            "{b:?}"
        );
    }

    /// A `w` x `h` grey image with a row of seven 2.5 px red discs along its top: ordinary
    /// markers that set the image's median marker area (21 px).
    fn median_row(w: usize, h: usize) -> RgbImage<'static> {
        let mut img = RgbImage::filled(w, h, GREY);
        for k in 0..7 {
            draw_disc(&mut img, 10.0 + 12.0 * k as f64, 10.0, 2.5, RED);
        }
        img
    }

    /// Draw an anti-aliased axis-aligned ellipse (semi-axes `a` along u, `b` along v, px) by
    /// 8x8 supersampling, as [`draw_disc`] draws a disc.
    fn draw_ellipse(img: &mut RgbImage, cu: f64, cv: f64, a: f64, b: f64, rgb: [u8; 3]) {
        let w = img.width as i64;
        for y in (cv - b - 1.0).floor() as i64..=(cv + b + 1.0).ceil() as i64 {
            for x in (cu - a - 1.0).floor() as i64..=(cu + a + 1.0).ceil() as i64 {
                let mut cov = 0.0;
                for sy in 0..8 {
                    for sx in 0..8 {
                        let px = x as f64 - 0.5 + (sx as f64 + 0.5) / 8.0;
                        let py = y as f64 - 0.5 + (sy as f64 + 0.5) / 8.0;
                        if ((px - cu) / a).powi(2) + ((py - cv) / b).powi(2) <= 1.0 {
                            cov += 1.0 / 64.0;
                        }
                    }
                }
                let i = ((y * w + x) * 3) as usize;
                for (q, &fg) in img.data.to_mut()[i..i + 3].iter_mut().zip(rgb.iter()) {
                    *q = (*q as f64 + cov * (fg as f64 - *q as f64)).round() as u8;
                }
            }
        }
    }

    #[test]
    fn a_marker_under_a_specular_glint_keeps_its_centre() {
        // A white glint over the left part of one marker: its pixels fail the colour test and
        // the chroma centroid of the rest sits 0.5-1 px right of the disc's centre. The disc
        // fitted without the glint's pixels is centred within 0.15 px.
        let p = Params::default();
        let mut img = median_row(120, 60);
        let (cu, cv) = (60.3, 40.2);
        draw_disc(&mut img, 10.0, 50.0, 2.5, RED);
        draw_disc(&mut img, cu, cv, 2.5, RED);
        draw_ellipse(&mut img, cu - 1.0, cv, 1.8, 1.5, [250, 250, 250]);
        let cl = Classifier::new(&p);
        let (mut sw, mut su) = (0.0, 0.0);
        for y in 34..47 {
            for x in 54..67 {
                let (r, g, b) = cl.px(&img.data, (y * img.width + x) * 3);
                let w = cl.gated_chroma(r, g, b);
                sw += w;
                su += w * x as f64;
            }
        }
        assert!(su / sw - cu > 0.5, "the plain centroid {}", su / sw);
        let seg = segment(&img, &p);
        let b = nearest_blob(&seg, cu, cv);
        assert!(b.refit, "{b:?}");
        assert!((b.u - cu).hypot(b.v - cv) < 0.15, "{b:?}");
        // the ordinary markers are not refitted (no glint)
        assert!(seg.blobs.iter().filter(|b| b.v < 20.0).all(|b| !b.refit));
    }

    #[test]
    fn a_dark_instruments_edge_is_not_taken_for_a_glint() {
        // The same bite, dark (a probe): no glint, so the occlusion path decides, not this one.
        let mut img = median_row(120, 60);
        draw_disc(&mut img, 60.3, 40.2, 2.5, RED);
        draw_ellipse(&mut img, 59.1, 40.2, 1.4, 1.2, [40, 40, 45]);
        let p = Params::default();
        let cl = Classifier::new(&p);
        let seg = segment(&img, &p);
        assert!(seg.blobs.len() >= 8);
        let mut table = scan_runs(&img, &cl);
        let comps = collect_components(&mut table);
        let a = comps
            .accs
            .iter()
            .find(|a| (a.sy / a.n - 40.2).abs() < 2.0 && a.n >= 5.0)
            .expect("the bitten marker's component");
        let spans = component_spans(a, &table.runs, &comps.next_run);
        let g = Glint::of(&img, &cl, &spans, [60.3, 40.2], 2.5);
        assert!(g.is_none());
    }

    #[test]
    fn one_large_elongated_marker_is_not_split_in_two() {
        // A marker nearer the light (or painted larger) and seen obliquely: 1.9x the median
        // area and 1.5 long as wide, so area and length both ask for a split, but it has no
        // neck and no dip. Cut in two on a hard blind set, such markers gave two centroids
        // 1-1.3 px apart and the chain took both.
        let p = Params::default();
        let mut img = median_row(120, 60);
        draw_ellipse(&mut img, 50.3, 40.2, 4.2, 2.8, RED);
        let seg = segment(&img, &p);
        let near: Vec<_> = seg
            .blobs
            .iter()
            .filter(|b| (b.u - 50.3).abs() < 6.0 && (b.v - 40.2).abs() < 6.0)
            .collect();
        assert_eq!(near.len(), 1, "{:?}", seg.blobs);
        assert!(!near[0].split, "{:?}", near[0]);
        assert!(
            (near[0].u - 50.3).abs() < 0.3 && (near[0].v - 40.2).abs() < 0.3,
            "{:?}",
            near[0]
        );
    }

    #[test]
    fn two_large_touching_markers_asked_to_split_in_three_give_two() {
        // Two touching discs larger than the image's median marker: the area says 3 markers,
        // the length 2 (too close to overrule the area). Where the 3-way cut's parts meet
        // inside a disc there is neither a dip nor a neck; the 2-way cut meets at the neck.
        let p = Params::default();
        let mut img = median_row(120, 60);
        const R: f64 = 3.0;
        draw_disc(&mut img, 40.0, 40.0, R, RED);
        draw_disc(&mut img, 40.0 + 2.0 * R, 40.0, R, RED);
        let seg = segment(&img, &p);
        let mut split: Vec<_> = seg.blobs.iter().filter(|b| b.split).collect();
        assert_eq!(split.len(), 2, "{:?}", seg.blobs);
        split.sort_by(|a, b| a.u.total_cmp(&b.u));
        for (b, u) in split.iter().zip([40.0, 40.0 + 2.0 * R]) {
            assert!((b.u - u).abs() < 0.6 && (b.v - 40.0).abs() < 0.6, "{b:?}");
        }
    }

    #[test]
    fn specks_streaks_and_big_patches_are_filtered() {
        let p = Params::default();
        let mut img = RgbImage::filled(200, 100, GREY);
        for k in 0..8 {
            draw_disc(&mut img, 10.0 + 12.0 * k as f64, 10.0, 3.5, RED);
        }
        draw_disc(&mut img, 150.0, 50.0, 0.7, RED); // speck
        draw_disc(&mut img, 100.0, 70.0, 15.0, RED); // big patch
        for x in 20..80 {
            for y in 60..62 {
                let i = (y * 200 + x) * 3;
                img.data.to_mut()[i..i + 3].copy_from_slice(&RED); // streak
            }
        }
        let seg = segment(&img, &p);
        assert_eq!(seg.blobs.len(), 8, "{:?}", seg.blobs);
        assert!(seg.n_components >= 11);
    }

    #[test]
    fn empty_image_has_no_blobs_and_too_many_is_flagged() {
        let mut p = Params::default();
        assert!(segment(&RgbImage::filled(50, 50, GREY), &p)
            .blobs
            .is_empty());
        let mut img = RgbImage::filled(200, 200, GREY);
        for k in 0..100 {
            draw_disc(
                &mut img,
                10.0 + 18.0 * (k % 10) as f64,
                10.0 + 18.0 * (k / 10) as f64,
                3.0,
                RED,
            );
        }
        p.max_blobs = 50;
        let seg = segment(&img, &p);
        assert!(seg.too_many && seg.blobs.is_empty());
    }
}
