//! Left/right re-alignment of the two ordered marker chains.
//!
//! Each view's chain is ordered base to tip on its own. When one view's segmentation gives an
//! extra fragment (a merged blob split once too often, a glint, a piece of the red cable next
//! to the tube) and misses a marker elsewhere, that view's chain is off by one slot between
//! the two, and slot-by-slot correspondence fails the epipolar test over the whole stretch.
//! The true correspondence is recovered as a monotone sequence alignment (Needleman-Wunsch)
//! of the two chains' blobs, scored by the epipolar distance of each matched pair, producing
//! exactly `n` marker slots: a blob of one view can be matched, can be a slot of its own (the
//! marker was not segmented in the other view: the targeted search then looks for it), or can
//! be skipped (not a marker).

/// Costs of the alignment, in units of one matched pair at the epipolar tolerance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignCosts {
    /// Epipolar distance that costs 1, px (the pipeline's `epipolar_tol_px`).
    pub tol_px: f64,
    /// Largest cost of one matched pair: a pair this far off is as bad as any worse one.
    pub mismatch: f64,
    /// A blob of one view that takes a slot alone (its marker unseen in the other view).
    pub one_view: f64,
    /// A blob of one view left out of the chain (not a marker).
    pub skip: f64,
}

impl AlignCosts {
    /// The costs used by the pipeline for epipolar tolerance `tol_px`. A pair at twice the
    /// tolerance costs as much as any mismatch (4); a gap (one-view slot or skipped blob)
    /// costs 1.5, so that replacing two mismatched pairs by a skip and a one-view slot pays
    /// and a single marginal pair is not traded for two gaps.
    pub fn for_tolerance(tol_px: f64) -> Self {
        Self {
            tol_px,
            mismatch: 4.0,
            one_view: 1.5,
            skip: 1.5,
        }
    }

    fn pair(&self, d: f64) -> f64 {
        if d.is_finite() {
            (d / self.tol_px).powi(2).min(self.mismatch)
        } else {
            self.mismatch
        }
    }
}

/// One marker slot of an alignment: the index of the left and of the right chain element
/// assigned to it (None: not seen in that view).
pub type AlignedSlot = (Option<usize>, Option<usize>);

/// Align chain elements `0..na` (left) and `0..nb` (right), both in base-to-tip order, into
/// exactly `n` slots. `epi(i, j)`: epipolar distance of left element `i` and right element
/// `j`, px. Returns the slots and the alignment's total cost, or None when `n` slots cannot
/// be made (fewer than `n` elements in both views together) or `n` is 0.
///
/// Ties go to the match, then to the left-only slot, so that two chains in register come
/// back unchanged.
pub fn align_chains<F>(
    na: usize,
    nb: usize,
    n: usize,
    costs: &AlignCosts,
    epi: F,
) -> Option<(Vec<AlignedSlot>, f64)>
where
    F: Fn(usize, usize) -> f64,
{
    if n == 0 || na + nb < n {
        return None;
    }
    // cost[i][j][s]: best cost having consumed i left and j right elements into s slots.
    let (wa, wb, ws) = (na + 1, nb + 1, n + 1);
    let idx = |i: usize, j: usize, s: usize| (i * wb + j) * ws + s;
    let mut cost = vec![f64::INFINITY; wa * wb * ws];
    // Move into each state: 0 match, 1 left alone, 2 right alone, 3 skip left, 4 skip right.
    let mut step = vec![u8::MAX; wa * wb * ws];
    cost[idx(0, 0, 0)] = 0.0;
    let pair: Vec<f64> = (0..na * nb)
        .map(|q| costs.pair(epi(q / nb.max(1), q % nb.max(1))))
        .collect();
    for i in 0..wa {
        for j in 0..wb {
            for s in 0..ws {
                if i == 0 && j == 0 {
                    continue;
                }
                let mut best = f64::INFINITY;
                let mut mv = u8::MAX;
                let mut offer = |c: f64, m: u8| {
                    if c < best {
                        best = c;
                        mv = m;
                    }
                };
                if i > 0 && j > 0 && s > 0 {
                    offer(
                        cost[idx(i - 1, j - 1, s - 1)] + pair[(i - 1) * nb + (j - 1)],
                        0,
                    );
                }
                if i > 0 && s > 0 {
                    offer(cost[idx(i - 1, j, s - 1)] + costs.one_view, 1);
                }
                if j > 0 && s > 0 {
                    offer(cost[idx(i, j - 1, s - 1)] + costs.one_view, 2);
                }
                if i > 0 {
                    offer(cost[idx(i - 1, j, s)] + costs.skip, 3);
                }
                if j > 0 {
                    offer(cost[idx(i, j - 1, s)] + costs.skip, 4);
                }
                cost[idx(i, j, s)] = best;
                step[idx(i, j, s)] = mv;
            }
        }
    }
    let total = cost[idx(na, nb, n)];
    if !total.is_finite() {
        return None;
    }
    let mut slots = Vec::with_capacity(n);
    let (mut i, mut j, mut s) = (na, nb, n);
    while i > 0 || j > 0 {
        match step[idx(i, j, s)] {
            0 => {
                slots.push((Some(i - 1), Some(j - 1)));
                (i, j, s) = (i - 1, j - 1, s - 1);
            }
            1 => {
                slots.push((Some(i - 1), None));
                (i, s) = (i - 1, s - 1);
            }
            2 => {
                slots.push((None, Some(j - 1)));
                (j, s) = (j - 1, s - 1);
            }
            3 => i -= 1,
            4 => j -= 1,
            _ => return None,
        }
    }
    slots.reverse();
    Some((slots, total))
}

/// Re-align two marker-slot chains (blob index per slot, -1 = gap): their blobs in slot order
/// are aligned by [`align_chains`] and returned as new slot chains of the same length.
/// `epi(a, b)`: epipolar distance of left blob `a` and right blob `b`, px. None when no
/// alignment exists.
pub fn realign_slots<F>(
    left: &[i64],
    right: &[i64],
    costs: &AlignCosts,
    epi: F,
) -> Option<(Vec<i64>, Vec<i64>)>
where
    F: Fn(usize, usize) -> f64,
{
    let n = left.len();
    if right.len() != n {
        return None;
    }
    let a: Vec<usize> = left
        .iter()
        .filter(|&&s| s >= 0)
        .map(|&s| s as usize)
        .collect();
    let b: Vec<usize> = right
        .iter()
        .filter(|&&s| s >= 0)
        .map(|&s| s as usize)
        .collect();
    let (slots, _) = align_chains(a.len(), b.len(), n, costs, |i, j| epi(a[i], b[j]))?;
    let pick = |e: Option<usize>, v: &[usize]| e.map(|k| v[k] as i64).unwrap_or(-1);
    Some((
        slots.iter().map(|&(l, _)| pick(l, &a)).collect(),
        slots.iter().map(|&(_, r)| pick(r, &b)).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stereo::tests::test_rig;
    use crate::stereo::StereoRig;

    /// 30 markers 1.2 mm apart on a bent tube 300 mm in front of the test rig, running
    /// across the epipolar lines (image v), projected into both views, px.
    fn tube(rig: &StereoRig) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let (mut l, mut r) = (Vec::new(), Vec::new());
        for k in 0..30 {
            let s = 1.2 * k as f64;
            let th = 0.02 * s;
            let x = [
                -40.0 + 20.0 * (1.0 - th.cos()),
                -15.0 + 20.0 * th.sin(),
                300.0 + 0.1 * s,
            ];
            let (pl, pr) = rig.project(&x);
            l.push(pl);
            r.push(pr);
        }
        (l, r)
    }

    fn epi_of<'a>(
        rig: &'a StereoRig,
        bl: &'a [[f64; 2]],
        br: &'a [[f64; 2]],
    ) -> impl Fn(usize, usize) -> f64 + 'a {
        let e = rig.essential();
        move |a, b| {
            let xl = rig.left.undistort(bl[a][0], bl[a][1], 20);
            let xr = rig.right.undistort(br[b][0], br[b][1], 20);
            rig.epipolar_distance_px(&e, xl, xr)
        }
    }

    #[test]
    fn chains_in_register_come_back_unchanged() {
        let rig = test_rig();
        let (bl, br) = tube(&rig);
        let slots: Vec<i64> = (0..30).collect();
        let costs = AlignCosts::for_tolerance(1.5);
        let (l, r) = realign_slots(&slots, &slots, &costs, epi_of(&rig, &bl, &br)).unwrap();
        assert_eq!(l, slots);
        assert_eq!(r, slots);
        // A gap in one view stays where it was.
        let mut gl = slots.clone();
        gl[12] = -1;
        let (l, r) = realign_slots(&gl, &slots, &costs, epi_of(&rig, &bl, &br)).unwrap();
        assert_eq!(l, gl);
        assert_eq!(r, slots);
    }

    #[test]
    fn an_extra_fragment_and_a_missing_marker_are_realigned() {
        let rig = test_rig();
        let (mut bl, br) = tube(&rig);
        // Left view: marker 10 in two fragments (blob 30 half a spacing along the tube) and
        // marker 20 not segmented. Its own chain is then 0..=9, 10, 30, 11..=19, 21..=29:
        // slots 11..=20 one marker off.
        let frag = [
            0.5 * (bl[10][0] + bl[11][0]) - 0.3,
            0.5 * (bl[10][1] + bl[11][1]),
        ];
        bl.push(frag);
        let mut left: Vec<i64> = (0..=10).collect();
        left.push(30);
        left.extend(11..=19);
        left.extend(21..=29);
        assert_eq!(left.len(), 30);
        let right: Vec<i64> = (0..30).collect();
        let costs = AlignCosts::for_tolerance(1.5);
        let epi = epi_of(&rig, &bl, &br);
        // Slot by slot, the shifted stretch fails the epipolar test.
        let bad = (0..30)
            .filter(|&k| epi(left[k] as usize, right[k] as usize) > 1.5)
            .count();
        assert!(bad >= 8, "{bad} shifted pairs fail");
        let (l, r) = realign_slots(&left, &right, &costs, &epi).unwrap();
        let mut want: Vec<i64> = (0..30).collect();
        want[20] = -1;
        assert_eq!(l, want, "left: fragment skipped, marker 20 a gap");
        assert_eq!(r, right);
        assert!((0..30)
            .filter(|&k| l[k] >= 0)
            .all(|k| epi(l[k] as usize, r[k] as usize) < 0.1));
    }

    #[test]
    fn a_chain_shifted_from_the_base_is_realigned() {
        let rig = test_rig();
        let (mut bl, br) = tube(&rig);
        // Right view: a stray blob before the base took slot 0, pushing the tip marker out.
        let mut brx = br.clone();
        brx.push([br[0][0] + 4.0, br[0][1] - 9.0]);
        bl.truncate(30);
        let left: Vec<i64> = (0..30).collect();
        let mut right: Vec<i64> = vec![30];
        right.extend(0..29);
        let costs = AlignCosts::for_tolerance(1.5);
        let (l, r) = realign_slots(&left, &right, &costs, epi_of(&rig, &bl, &brx)).unwrap();
        assert_eq!(l, left);
        let mut want: Vec<i64> = (0..29).collect();
        want.push(-1);
        assert_eq!(r, want);
    }

    #[test]
    fn too_few_elements_give_no_alignment() {
        let costs = AlignCosts::for_tolerance(1.5);
        assert!(align_chains(3, 2, 6, &costs, |_, _| 0.0).is_none());
        assert!(align_chains(3, 3, 0, &costs, |_, _| 0.0).is_none());
        let (slots, c) =
            align_chains(3, 3, 4, &costs, |i, j| if i == j { 0.0 } else { 9.0 }).unwrap();
        assert_eq!(slots.len(), 4);
        assert!(c.is_finite());
    }

    #[test]
    fn alignments_are_monotone_slot_chains_of_each_element_at_most_once() {
        // Pseudo-random chains and distances (a fixed LCG): whatever the costs, the result is
        // n slots, each element in at most one, in increasing order in both views.
        let mut x: u64 = 12345;
        let mut rnd = move || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) as f64 / (1u64 << 31) as f64
        };
        let costs = AlignCosts::for_tolerance(1.5);
        for _ in 0..200 {
            let n = 1 + (rnd() * 12.0) as usize;
            let na = (rnd() * (n as f64 + 3.0)) as usize;
            let nb = (rnd() * (n as f64 + 3.0)) as usize;
            let d: Vec<f64> = (0..na * nb).map(|_| rnd() * 6.0).collect();
            let got = align_chains(na, nb, n, &costs, |i, j| d[i * nb + j]);
            let Some((slots, c)) = got else {
                assert!(na + nb < n);
                continue;
            };
            assert_eq!(slots.len(), n);
            assert!(c.is_finite() && c >= 0.0);
            for pick in [|s: &AlignedSlot| s.0, |s: &AlignedSlot| s.1] {
                let seq: Vec<usize> = slots.iter().filter_map(pick).collect();
                assert!(seq.windows(2).all(|w| w[0] < w[1]), "{slots:?}");
            }
            assert!(slots.iter().all(|s| s.0.is_some() || s.1.is_some()));
        }
    }
}
