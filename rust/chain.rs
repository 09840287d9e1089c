//! Ordering the blobs of one image base -> tip.
//!
//! A beam search over chains that start at the base anchor (marker 1 sits at the fixed end of
//! the manipulator, stable across frames) and step by about one marker spacing in a smoothly
//! turning direction. Each step predicts the next marker by continuing the last step with the
//! last turn (a discrete constant-curvature model) and scores candidates by their squared distance
//! from the prediction in units of the spacing; a marker may be skipped at a fixed cost (hidden
//! or merged marker). Blobs far from every prediction (a red distractor elsewhere in the image)
//! are never visited, and a distractor next to the chain loses against the marker that fits the
//! spacing and the direction.

use crate::params::Params;

/// An ordered chain: `slots[k]` is the blob index of marker k+1, or -1 when skipped.
#[derive(Clone, Debug, PartialEq)]
pub struct Chain {
    pub slots: Vec<i64>,
    /// Sum of the step costs (dimensionless).
    pub cost: f64,
    /// Spacing used to start the search, px.
    pub spacing: f64,
    /// Skipped slots.
    pub n_missing: usize,
}

/// Median nearest-neighbour distance of the points, px (`None` for fewer than two points).
pub fn estimate_spacing(pts: &[[f64; 2]]) -> Option<f64> {
    if pts.len() < 2 {
        return None;
    }
    let mut nn: Vec<f64> = pts
        .iter()
        .enumerate()
        .map(|(i, a)| {
            pts.iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, b)| dist(*a, *b))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    crate::numerics::median(&mut nn).filter(|d| *d > 0.0)
}

#[inline]
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

#[derive(Clone)]
struct State {
    slots: Vec<i64>,
    used: Vec<u64>,
    pos: [f64; 2],
    /// Slot that `pos` stands for (it lags behind while markers are skipped before the first
    /// step has given a direction).
    pos_slot: usize,
    dir: Option<[f64; 2]>,
    turn: f64,
    /// Turns measured so far (the first step gives a direction, no turn).
    n_turns: u32,
    step: f64,
    cost: f64,
    missing: usize,
    consecutive: usize,
    /// Last observed (not predicted) blob, its slot and the step direction into it: after
    /// skipped markers the next direction and turn are measured from here over the whole gap,
    /// not from the predicted position (whose error the turn would amplify).
    obs_pos: [f64; 2],
    obs_slot: usize,
    obs_dir: Option<[f64; 2]>,
}

/// Signed angle from direction `a` to direction `b` (unit vectors), rad.
fn angle(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] * b[1] - a[1] * b[0]).atan2(a[0] * b[0] + a[1] * b[1])
}

impl State {
    fn is_used(&self, i: usize) -> bool {
        self.used[i / 64] >> (i % 64) & 1 == 1
    }

    fn observe(&self, i: usize, b: [f64; 2], cost: f64, max_turn: f64) -> Option<State> {
        let s = [b[0] - self.pos[0], b[1] - self.pos[1]];
        let len = (s[0] * s[0] + s[1] * s[1]).sqrt();
        if len < 1e-9 {
            return None;
        }
        let mut nd = [s[0] / len, s[1] / len];
        let turn = match (self.dir, self.obs_dir) {
            (Some(_), Some(od)) if self.consecutive > 0 => {
                // Across `gap` steps of a constant turn `t` from the last observed marker
                // (entered along `od`), the chord points along `od` turned by t (gap + 1) / 2
                // and the last step along `od` turned by t gap.
                let c = [b[0] - self.obs_pos[0], b[1] - self.obs_pos[1]];
                let cl = (c[0] * c[0] + c[1] * c[1]).sqrt();
                if cl < 1e-9 {
                    return None;
                }
                let gap = (self.slots.len() - self.obs_slot) as f64;
                let t = 2.0 * angle(od, [c[0] / cl, c[1] / cl]) / (gap + 1.0);
                if t.abs() > max_turn {
                    return None;
                }
                nd = rotate(od, gap * t);
                t
            }
            (Some(d), _) => {
                let ang = angle(d, nd);
                if ang.abs() > max_turn {
                    return None;
                }
                ang
            }
            (None, _) => 0.0,
        };
        let mut next = self.clone();
        next.obs_pos = b;
        next.obs_slot = self.slots.len();
        next.obs_dir = Some(nd);
        next.pos_slot = self.slots.len();
        next.slots.push(i as i64);
        next.used[i / 64] |= 1 << (i % 64);
        next.pos = b;
        next.dir = Some(nd);
        // The predicted turn is smoothed over the last steps: one noisy centroid (a split or
        // partly hidden marker) would otherwise double its error into the next prediction,
        // while the true turn changes little per marker (at most ~5 deg at a full bend).
        next.turn = if self.n_turns > 0 {
            0.5 * self.turn + 0.5 * turn
        } else {
            turn
        };
        next.n_turns = if self.dir.is_some() {
            self.n_turns + 1
        } else {
            0
        };
        // The step length follows perspective and foreshortening changes along the chain slowly.
        next.step = if self.dir.is_some() && self.consecutive == 0 {
            0.6 * self.step + 0.4 * len
        } else {
            self.step
        };
        next.cost += cost;
        next.consecutive = 0;
        Some(next)
    }
}

fn rotate(d: [f64; 2], a: f64) -> [f64; 2] {
    let (s, c) = a.sin_cos();
    [c * d[0] - s * d[1], s * d[0] + c * d[1]]
}

/// Order `pts` (blob centroids, px) into a chain of `p.n_markers` slots starting at `anchor`
/// (expected image position of marker 1, px). `None` when no chain with at most `p.max_missing`
/// skipped markers exists.
pub fn order_chain(pts: &[[f64; 2]], anchor: [f64; 2], p: &Params) -> Option<Chain> {
    order_chain_with(pts, anchor, p, p.max_missing)
}

/// [`order_chain`] allowing `max_missing` skipped markers (at most two in a row).
pub fn order_chain_with(
    pts: &[[f64; 2]],
    anchor: [f64; 2],
    p: &Params,
    max_missing: usize,
) -> Option<Chain> {
    let n = p.n_markers;
    let spacing = if p.spacing_px > 0.0 {
        p.spacing_px
    } else {
        estimate_spacing(pts)?
    };
    if !anchor[0].is_finite()
        || !anchor[1].is_finite()
        || pts.iter().any(|q| !q[0].is_finite() || !q[1].is_finite())
    {
        return None;
    }
    let words = pts.len().div_ceil(64).max(1);
    let root = State {
        slots: Vec::with_capacity(n),
        used: vec![0; words],
        pos: anchor,
        pos_slot: 0,
        dir: None,
        turn: 0.0,
        n_turns: 0,
        step: spacing,
        cost: 0.0,
        missing: 0,
        consecutive: 0,
        obs_pos: anchor,
        obs_slot: 0,
        obs_dir: None,
    };
    let mut beam: Vec<State> = Vec::new();
    for (i, &q) in pts.iter().enumerate() {
        let d = dist(q, anchor);
        if d <= p.anchor_radius * spacing {
            let mut s = root.clone();
            s.slots.push(i as i64);
            s.used[i / 64] |= 1 << (i % 64);
            s.pos = q;
            s.obs_pos = q;
            s.cost = (d / spacing).powi(2);
            beam.push(s);
        }
    }
    if max_missing > 0 {
        let mut s = root.clone();
        s.slots.push(-1);
        s.cost = p.miss_cost;
        s.missing = 1;
        s.consecutive = 1;
        beam.push(s);
    }
    for _ in 1..n {
        let mut children: Vec<State> = Vec::new();
        for st in &beam {
            match st.dir {
                None => {
                    // No direction yet: any blob as many spacings away from the current point as
                    // slots separate them (one, or more across skipped markers).
                    let gap = (st.slots.len() - st.pos_slot) as f64;
                    let expect = st.step * gap;
                    for (i, &q) in pts.iter().enumerate() {
                        if st.is_used(i) {
                            continue;
                        }
                        let d = dist(q, st.pos);
                        if d >= expect - 0.5 * st.step && d <= expect + 0.6 * st.step {
                            let c = ((d - expect) / st.step).powi(2);
                            if let Some(c2) = st.observe(i, q, c, p.max_turn_rad) {
                                children.push(c2);
                            }
                        }
                    }
                    if st.missing < max_missing && st.consecutive < 2 {
                        let mut s = st.clone();
                        s.slots.push(-1);
                        s.cost += p.miss_cost;
                        s.missing += 1;
                        s.consecutive += 1;
                        children.push(s);
                    }
                }
                Some(dir) => {
                    let d = rotate(dir, st.turn);
                    let pred = [st.pos[0] + d[0] * st.step, st.pos[1] + d[1] * st.step];
                    let r = p.search_radius * st.step;
                    for (i, &q) in pts.iter().enumerate() {
                        if st.is_used(i) {
                            continue;
                        }
                        let e = dist(q, pred);
                        if e <= r {
                            if let Some(c2) =
                                st.observe(i, q, (e / st.step).powi(2), p.max_turn_rad)
                            {
                                children.push(c2);
                            }
                        }
                    }
                    if st.missing < max_missing && st.consecutive < 2 {
                        let mut s = st.clone();
                        s.pos_slot = s.slots.len();
                        s.slots.push(-1);
                        s.pos = pred;
                        s.dir = Some(d);
                        s.cost += p.miss_cost;
                        s.missing += 1;
                        s.consecutive += 1;
                        children.push(s);
                    }
                }
            }
        }
        if children.is_empty() {
            return None;
        }
        // Stable sort keeps generation order on ties: the search is deterministic.
        children.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        // Paths that agree on their last two slots can only differ in the past: keep the cheapest.
        let mut kept: Vec<State> = Vec::with_capacity(p.beam_width);
        for c in children {
            let k = c.slots.len();
            let key = (c.slots[k - 1], c.slots[k - 2]);
            if kept.iter().any(|o| (o.slots[k - 1], o.slots[k - 2]) == key) {
                continue;
            }
            kept.push(c);
            if kept.len() == p.beam_width {
                break;
            }
        }
        beam = kept;
    }
    let best = beam.into_iter().next()?;
    if best.slots.iter().all(|&s| s < 0) {
        return None;
    }
    Some(Chain {
        n_missing: best.missing,
        cost: best.cost,
        spacing,
        slots: best.slots,
    })
}

/// Find the two ends of the best complete chain through the blobs of one image, without an
/// anchor: every end-like blob (at most one neighbour within 1.6 spacings) is tried as a start.
/// Returns `(first end, last end, chain)`; the chain is ordered from the first end.
pub fn find_ends(pts: &[[f64; 2]], p: &Params) -> Option<([f64; 2], [f64; 2], Chain)> {
    find_ends_with(pts, p, p.max_missing)
}

/// [`find_ends`] where, when no start gives a chain skipping at most one marker, up to
/// `max_missing` may be skipped.
pub fn find_ends_with(
    pts: &[[f64; 2]],
    p: &Params,
    max_missing: usize,
) -> Option<([f64; 2], [f64; 2], Chain)> {
    let spacing = if p.spacing_px > 0.0 {
        p.spacing_px
    } else {
        estimate_spacing(pts)?
    };
    let mut starts: Vec<(usize, usize)> = pts
        .iter()
        .enumerate()
        .map(|(i, a)| {
            (
                pts.iter()
                    .filter(|b| dist(*a, **b) <= 1.6 * spacing)
                    .count()
                    - 1,
                i,
            )
        })
        .filter(|(c, _)| *c <= 1)
        .collect();
    starts.sort();
    starts.truncate(12);
    // One skipped marker at most; only when no start gives such a chain, as many as a chain
    // may skip (several markers lost in one view, e.g. a merged run the split could not cut).
    for allowed in [1, max_missing.max(1)] {
        let mut best: Option<([f64; 2], [f64; 2], Chain)> = None;
        for &(_, i) in &starts {
            let Some(ch) = order_chain_with(pts, pts[i], p, allowed) else {
                continue;
            };
            if ch.slots[0] != i as i64 {
                continue;
            }
            let last = *ch.slots.iter().rev().find(|&&s| s >= 0).unwrap() as usize;
            if best.as_ref().is_none_or(|b| ch.cost < b.2.cost) {
                best = Some((pts[i], pts[last], ch));
            }
        }
        if best.is_some() || allowed == max_missing.max(1) {
            return best;
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on an arc: start (u0, v0), heading `h0`, turning `dturn` per step, spacing `d`.
    pub fn arc(n: usize, d: f64, h0: f64, dturn: f64) -> Vec<[f64; 2]> {
        let mut pts = vec![[300.0, 100.0]];
        let mut h = h0;
        for _ in 1..n {
            let last = *pts.last().unwrap();
            pts.push([last[0] + d * h.cos(), last[1] + d * h.sin()]);
            h += dturn;
        }
        pts
    }

    fn shuffled(pts: &[[f64; 2]], seed: u64) -> (Vec<[f64; 2]>, Vec<usize>) {
        // Deterministic permutation (LCG), returning where each original point went.
        let mut idx: Vec<usize> = (0..pts.len()).collect();
        let mut s = seed;
        for i in (1..idx.len()).rev() {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            idx.swap(i, (s >> 33) as usize % (i + 1));
        }
        let out = idx.iter().map(|&i| pts[i]).collect();
        let mut pos = vec![0; pts.len()];
        for (k, &i) in idx.iter().enumerate() {
            pos[i] = k;
        }
        (out, pos)
    }

    #[test]
    fn straight_and_bent_chains_are_ordered_from_the_anchor() {
        let p = Params::default();
        for (h0, turn) in [(1.57, 0.0), (1.2, 0.05), (0.3, -0.06), (2.5, 0.045)] {
            let truth = arc(30, 10.0, h0, turn);
            let (pts, pos) = shuffled(&truth, 7);
            let ch = order_chain(&pts, truth[0], &p).unwrap();
            let expect: Vec<i64> = (0..30).map(|k| pos[k] as i64).collect();
            assert_eq!(ch.slots, expect, "h0 {h0} turn {turn}");
            assert_eq!(ch.n_missing, 0);
        }
    }

    #[test]
    fn a_distractor_next_to_the_chain_and_far_away_is_ignored() {
        let p = Params::default();
        let truth = arc(30, 10.0, 1.4, 0.04);
        let mut pts = truth.clone();
        pts.push([truth[12][0] + 7.0, truth[12][1] - 6.0]); // beside marker 13, off the path
        pts.push([900.0, 700.0]);
        let ch = order_chain(&pts, truth[0], &p).unwrap();
        assert_eq!(ch.slots, (0..30).collect::<Vec<i64>>());
    }

    #[test]
    fn a_hidden_marker_leaves_a_gap_in_its_slot() {
        let p = Params::default();
        let truth = arc(30, 10.0, 1.4, 0.04);
        for hidden in [0usize, 1, 9, 29] {
            let pts: Vec<_> = truth
                .iter()
                .enumerate()
                .filter(|(k, _)| *k != hidden)
                .map(|(_, q)| *q)
                .collect();
            let ch = order_chain(&pts, truth[0], &p).unwrap();
            let expect: Vec<i64> = (0..30)
                .map(|k| {
                    if k == hidden {
                        -1
                    } else if k < hidden {
                        k as i64
                    } else {
                        k as i64 - 1
                    }
                })
                .collect();
            assert_eq!(ch.slots, expect, "hidden {hidden}");
            assert_eq!(ch.n_missing, 1);
        }
    }

    #[test]
    fn ends_are_found_without_an_anchor() {
        let p = Params::default();
        let truth = arc(30, 10.0, 0.9, 0.05);
        let (pts, _) = shuffled(&truth, 3);
        let (a, b, ch) = find_ends(&pts, &p).unwrap();
        let ends = [truth[0], truth[29]];
        assert!(ends.contains(&a) && ends.contains(&b) && a != b);
        assert_eq!(ch.n_missing, 0);
    }

    #[test]
    fn too_few_blobs_or_no_anchor_blob_gives_no_chain() {
        let p = Params::default();
        let truth = arc(30, 10.0, 0.9, 0.05);
        assert!(order_chain(&truth[..20], truth[0], &p).is_none());
        assert!(order_chain(&truth, [2000.0, 2000.0], &p).is_none());
        assert!(order_chain(&[], truth[0], &p).is_none());
    }

    #[test]
    fn alternating_gaps_on_a_bend_keep_the_chain() {
        // The right view of a randomised "merges" frame (validation seed): three markers lost
        // one apart around a merged run. Predicting from the predicted position after a gap
        // amplified its error into the turn and lost the chain; measured from the last
        // observed marker over the gap, it holds.
        let pts = [
            [400.8, 551.3],
            [400.8, 541.9],
            [400.8, 532.3],
            [400.6, 522.9],
            [400.8, 513.3],
            [401.2, 503.5],
            [401.2, 494.6],
            [401.8, 485.0],
            [402.2, 475.6],
            [402.6, 466.2],
            [403.0, 456.8],
            [403.5, 447.4],
            [404.2, 437.9],
            [404.7, 428.5],
            [405.6, 419.1],
            [407.2, 400.1],
            [409.8, 380.8],
            [411.6, 362.5],
            [412.8, 353.1],
            [414.1, 343.8],
            [415.4, 334.4],
            [416.9, 324.9],
            [418.5, 315.6],
            [419.9, 306.4],
            [421.5, 297.0],
            [423.1, 287.6],
            [425.0, 278.3],
        ];
        let p = Params::default();
        let ch = order_chain(&pts, [400.75, 551.33], &p).unwrap();
        let mut expect: Vec<i64> = (0..15).collect();
        expect.extend([-1, 15, -1, 16, -1]);
        expect.extend(17..27);
        assert_eq!(ch.slots, expect);
        assert_eq!(ch.n_missing, 3);
    }

    #[test]
    fn noisy_centroids_at_an_inflection_keep_the_chain() {
        // The right view of a blind-renderer frame (benchmarks/extract_blind.py, validation
        // seed): an S-bend against a peg where touching markers were cut into uneven pieces,
        // so the measured turn jumps +12, +8, -17, +11 deg over four markers. Continuing the
        // last turn doubled each jump into the next prediction and lost the chain; the
        // smoothed turn holds it.
        let pts = [
            [348.6, 433.5],
            [358.0, 432.9],
            [367.2, 431.9],
            [376.6, 430.3],
            [385.8, 428.4],
            [394.3, 426.1],
            [403.0, 423.3],
            [411.0, 420.0],
            [418.8, 416.6],
            [426.8, 412.4],
            [434.0, 408.0],
            [440.9, 403.3],
            [447.4, 398.3],
            [453.6, 392.8],
            [459.3, 386.7],
            [464.6, 380.7],
            [469.3, 374.3],
            [473.5, 367.8],
            [477.4, 360.6],
            [480.6, 353.4],
            [483.3, 345.9],
            [485.5, 338.2],
            [487.6, 330.1],
            [491.0, 323.1],
            [495.8, 315.8],
            [497.9, 308.4],
            [501.7, 301.0],
            [506.0, 293.9],
            [510.7, 286.9],
            [515.7, 279.9],
        ];
        let p = Params::default();
        let ch = order_chain(&pts, [348.64, 433.77], &p).unwrap();
        assert_eq!(ch.slots, (0..30).collect::<Vec<i64>>());
        assert_eq!(ch.n_missing, 0);
    }
}
