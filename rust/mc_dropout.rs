//! Monte-Carlo dropout through a ReLU MLP: K stochastic passes per sample, without a GEMM.
//!
//! MC dropout (Gal & Ghahramani, ICML 2016) runs the same input K times with fresh dropout
//! masks. For one sample, a batched dense forward costs K x (H1 x H2 + H2 x O) multiply-adds.
//! Two exact rewrites make it several times cheaper:
//!
//! * The first layer's output `a = relu(W0 x + b0)` is the same in every pass (dropout acts on
//!   it afterwards), so it is computed once. Only its *active* units (a_j > 0, typically half)
//!   can contribute to the next layer.
//! * The next layer's pre-activation is then `z_k = b1 + sum_{j kept} c_j` with
//!   `c_j = W1[:, j] a_j / (1 - p)`. Computing `full = b1 + sum_{j active} c_j` once, each pass
//!   only *subtracts* the dropped units' rows (a fraction p = 0.3 of the active ones): about
//!   0.3 x 0.5 of the dense work, as contiguous, vectorised row updates.
//! * Later layers see per-pass activations; they accumulate only rows of units that are both
//!   non-zero after ReLU and kept (about 35 %), again as row updates (`W^T` stored row-major).
//!
//! Masks come from xoshiro256++ (Blackman & Vigna 2018), 16 bits per unit: a unit is dropped
//! when its draw is below `round(p * 65536)`, and kept units are scaled by `1 / (1 - p_eff)`
//! with `p_eff = round(p * 65536) / 65536` so the estimator stays exactly unbiased for the
//! masks it uses (|p_eff - p| <= 7.6e-6). Each sample's stream is seeded from (seed, sample
//! index) alone, so results do not depend on threading or batching.

use std::sync::Mutex;

use rayon::prelude::*;

use crate::error::{Error, Result};

/// One Linear layer: `y = W x + b`, `W` given as (out, in) row-major.
#[derive(Debug, Clone)]
pub struct Layer {
    pub n_in: usize,
    pub n_out: usize,
    /// (out, in) row-major for the first layer, (in, out) row-major (W transposed) otherwise.
    weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A ReLU MLP with dropout after every hidden layer, ready for MC-dropout inference.
#[derive(Debug)]
pub struct McDropoutMlp {
    layers: Vec<Layer>,
    drop_threshold: u32,
    inv_keep: f32,
    /// reused work buffers: allocating them per call costs more than a small K's passes
    spare: Mutex<Vec<Scratch>>,
}

/// xoshiro256++; a draw gives four 16-bit mask values.
struct Rng {
    s: [u64; 4],
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    fn new(seed: u64, stream: u64) -> Self {
        // splitmix64 expansion is the seeding the xoshiro authors recommend
        let mut st = seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let s = [
            splitmix64(&mut st),
            splitmix64(&mut st),
            splitmix64(&mut st),
            splitmix64(&mut st),
        ];
        Rng { s }
    }

    #[inline(always)]
    fn next_u64(&mut self) -> u64 {
        let result = (self.s[0].wrapping_add(self.s[3]))
            .rotate_left(23)
            .wrapping_add(self.s[0]);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }
}

/// Per-thread work buffers.
#[derive(Debug)]
struct Scratch {
    a0: Vec<f32>,
    active: Vec<usize>,
    full: Vec<f32>,
    z: Vec<f32>,
    act: Vec<f32>,
    sel: Vec<usize>,
    outs: Vec<f32>,
}

#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * *xi;
    }
}

impl McDropoutMlp {
    /// Build from the Linear layers in order: `weights[i]` is (out_i, in_i) row-major with
    /// its `dims[i] = (out_i, in_i)`, `biases[i]` has out_i entries; `p` in [0, 1).
    /// At least two layers (one hidden layer) and matching widths are required.
    pub fn new(
        weights: Vec<Vec<f32>>,
        dims: Vec<(usize, usize)>,
        biases: Vec<Vec<f32>>,
        p: f32,
    ) -> Result<Self> {
        if weights.len() < 2 || weights.len() != dims.len() || weights.len() != biases.len() {
            return Err(Error::InvalidArgument(format!(
                "mc_dropout: need >= 2 layers with one weight, shape and bias each, got {} / {} / {}",
                weights.len(),
                dims.len(),
                biases.len()
            )));
        }
        if !(0.0..1.0).contains(&p) {
            return Err(Error::InvalidArgument(format!(
                "mc_dropout: dropout p must be in [0, 1), got {p}"
            )));
        }
        let mut layers = Vec::with_capacity(weights.len());
        for (i, ((w, &(n_out, n_in)), b)) in weights.into_iter().zip(&dims).zip(biases).enumerate()
        {
            if w.len() != n_out * n_in || b.len() != n_out {
                return Err(Error::InvalidArgument(format!(
                    "mc_dropout: layer {i}: weight has {} values for ({n_out}, {n_in}), bias {}",
                    w.len(),
                    b.len()
                )));
            }
            if i > 0 && n_in != dims[i - 1].0 {
                return Err(Error::InvalidArgument(format!(
                    "mc_dropout: layer {i} takes {n_in} inputs but layer {} gives {}",
                    i - 1,
                    dims[i - 1].0
                )));
            }
            let weights = if i == 0 {
                w
            } else {
                // transpose so that one input unit's fan-out is a contiguous row
                let mut t = vec![0.0f32; w.len()];
                for o in 0..n_out {
                    for j in 0..n_in {
                        t[j * n_out + o] = w[o * n_in + j];
                    }
                }
                t
            };
            layers.push(Layer {
                n_in,
                n_out,
                weights,
                bias: b,
            });
        }
        let drop_threshold = (p as f64 * 65536.0).round() as u32;
        let p_eff = drop_threshold as f64 / 65536.0;
        if p_eff >= 1.0 {
            return Err(Error::InvalidArgument(format!(
                "mc_dropout: p = {p} rounds to 1 at 16-bit resolution"
            )));
        }
        Ok(McDropoutMlp {
            layers,
            drop_threshold,
            inv_keep: (1.0 / (1.0 - p_eff)) as f32,
            spare: Mutex::new(Vec::new()),
        })
    }

    /// Number of inputs F.
    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }

    /// Number of outputs O.
    pub fn n_out(&self) -> usize {
        self.layers.last().map(|l| l.n_out).unwrap_or(0)
    }

    /// The dropout probability actually applied (16-bit resolution).
    pub fn p_effective(&self) -> f64 {
        self.drop_threshold as f64 / 65536.0
    }

    fn scratch(&self, k: usize) -> Scratch {
        let widest = self.layers.iter().map(|l| l.n_out).max().unwrap_or(0);
        let l0 = &self.layers[0];
        let l1 = &self.layers[1];
        Scratch {
            a0: vec![0.0; l0.n_out],
            active: Vec::with_capacity(l0.n_out),
            full: vec![0.0; l1.n_out],
            z: vec![0.0; widest],
            act: vec![0.0; widest],
            sel: vec![0; widest],
            outs: vec![0.0; k * self.n_out()],
        }
    }

    /// MC dropout for one sample: `x` (F,), K passes; writes the mean and the standard
    /// deviation (1/K normalisation) of the outputs into `mean` and `std` (O,) each.
    fn run_sample(
        &self,
        x: &[f32],
        k: usize,
        rng: &mut Rng,
        s: &mut Scratch,
        mean: &mut [f32],
        std: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports the features the function is compiled for.
                unsafe { self.run_sample_avx2(x, k, rng, s, mean, std) };
                return;
            }
        }
        self.run_sample_impl(x, k, rng, s, mean, std);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_sample_avx2(
        &self,
        x: &[f32],
        k: usize,
        rng: &mut Rng,
        s: &mut Scratch,
        mean: &mut [f32],
        std: &mut [f32],
    ) {
        // the inlined body is compiled again with 8-wide vectors
        self.run_sample_impl(x, k, rng, s, mean, std);
    }

    #[inline(always)]
    fn run_sample_impl(
        &self,
        x: &[f32],
        k: usize,
        rng: &mut Rng,
        s: &mut Scratch,
        mean: &mut [f32],
        std: &mut [f32],
    ) {
        let l0 = &self.layers[0];
        let l1 = &self.layers[1];
        let n_layers = self.layers.len();
        let n_out = self.n_out();
        let thr = self.drop_threshold;
        let inv_keep = self.inv_keep;

        // shared first layer
        s.active.clear();
        for o in 0..l0.n_out {
            let row = &l0.weights[o * l0.n_in..(o + 1) * l0.n_in];
            let mut acc = l0.bias[o];
            for (w, xi) in row.iter().zip(x) {
                acc += w * xi;
            }
            s.a0[o] = acc.max(0.0);
            if acc > 0.0 {
                s.active.push(o);
            }
        }
        // the second layer's pre-activation with every active unit kept; each pass subtracts
        // the scaled rows of the units it drops
        let d1 = l1.n_out;
        s.full.copy_from_slice(&l1.bias);
        for &j in &s.active {
            s.a0[j] *= inv_keep;
            axpy(&mut s.full, s.a0[j], &l1.weights[j * d1..(j + 1) * d1]);
        }

        let n_active = s.active.len();
        for pass in 0..k {
            // Branch-free compaction of the dropped units first: a data-dependent branch per
            // unit (30 % taken at random) would mispredict about a third of the time.
            let mut n_sel = 0;
            let mut r = 0;
            while r < n_active {
                let mut bits = rng.next_u64();
                for _ in 0..4.min(n_active - r) {
                    s.sel[n_sel] = s.active[r];
                    n_sel += (((bits & 0xFFFF) as u32) < thr) as usize;
                    bits >>= 16;
                    r += 1;
                }
            }
            let z = &mut s.z[..d1];
            z.copy_from_slice(&s.full);
            for &j in &s.sel[..n_sel] {
                axpy(z, -s.a0[j], &l1.weights[j * d1..(j + 1) * d1]);
            }
            let mut width = d1;
            for layer in &self.layers[2..n_layers] {
                // z holds a hidden pre-activation: ReLU, dropout, then this layer; one draw
                // per unit whatever its sign keeps the stream layout fixed
                let mut n_sel = 0;
                let mut j = 0;
                while j < width {
                    let mut bits = rng.next_u64();
                    for _ in 0..4.min(width - j) {
                        let a = s.z[j];
                        s.sel[n_sel] = j;
                        s.act[n_sel] = a * inv_keep;
                        let kept = ((bits & 0xFFFF) as u32) >= thr;
                        n_sel += (kept & (a > 0.0)) as usize;
                        bits >>= 16;
                        j += 1;
                    }
                }
                let zo = &mut s.z[..layer.n_out];
                zo.copy_from_slice(&layer.bias);
                for (&j, &a) in s.sel[..n_sel].iter().zip(&s.act[..n_sel]) {
                    axpy(
                        zo,
                        a,
                        &layer.weights[j * layer.n_out..(j + 1) * layer.n_out],
                    );
                }
                width = layer.n_out;
            }
            s.outs[pass * n_out..(pass + 1) * n_out].copy_from_slice(&s.z[..n_out]);
        }

        // two-pass mean and variance: outputs are O(1) with sigma ~1e-2, so a one-pass
        // sum of squares would lose most digits in f32
        mean.fill(0.0);
        for pass in 0..k {
            axpy(mean, 1.0, &s.outs[pass * n_out..(pass + 1) * n_out]);
        }
        let inv_k = 1.0 / k as f32;
        mean.iter_mut().for_each(|m| *m *= inv_k);
        std.fill(0.0);
        for pass in 0..k {
            let o = &s.outs[pass * n_out..(pass + 1) * n_out];
            for ((v, &y), &m) in std.iter_mut().zip(o).zip(mean.iter()) {
                let d = y - m;
                *v += d * d;
            }
        }
        std.iter_mut().for_each(|v| *v = (*v * inv_k).sqrt());
    }

    /// MC dropout for N samples: `x` is (N, F) row-major; returns `(mean, std)`, each (N, O)
    /// row-major. `num_threads`: 1 runs on the calling thread, 0 uses all cores, otherwise a
    /// pool of that size is built for this call (never the global pool).
    pub fn run(
        &self,
        x: &[f32],
        k: usize,
        seed: u64,
        num_threads: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let f = self.n_in();
        if k == 0 {
            return Err(Error::InvalidArgument("mc_dropout: k must be >= 1".into()));
        }
        if x.len() % f != 0 {
            return Err(Error::InvalidArgument(format!(
                "mc_dropout: input has {} values, not a multiple of F = {f}",
                x.len()
            )));
        }
        let n = x.len() / f;
        let o = self.n_out();
        let mut mean = vec![0.0f32; n * o];
        let mut std = vec![0.0f32; n * o];
        let work = |(i, (m, s)): (usize, (&mut [f32], &mut [f32])), scratch: &mut Scratch| {
            let mut rng = Rng::new(seed, i as u64);
            self.run_sample(&x[i * f..(i + 1) * f], k, &mut rng, scratch, m, s);
        };
        if num_threads == 1 || n <= 1 {
            let spare = self.spare.lock().ok().and_then(|mut v| v.pop());
            let mut scratch = match spare {
                Some(mut sc) => {
                    sc.outs.resize(k * o, 0.0);
                    sc
                }
                None => self.scratch(k),
            };
            for item in mean.chunks_mut(o).zip(std.chunks_mut(o)).enumerate() {
                work(item, &mut scratch);
            }
            if let Ok(mut v) = self.spare.lock() {
                v.push(scratch);
            }
        } else {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(num_threads)
                .build()
                .map_err(|e| Error::InvalidArgument(format!("mc_dropout: thread pool: {e}")))?;
            pool.install(|| {
                mean.par_chunks_mut(o)
                    .zip(std.par_chunks_mut(o))
                    .enumerate()
                    .for_each_init(|| self.scratch(k), |scratch, item| work(item, scratch));
            });
        }
        Ok((mean, std))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic network: weights from a fixed LCG in [-0.5, 0.5).
    fn net(widths: &[usize], p: f32) -> (McDropoutMlp, Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let mut st = 12345u64;
        let mut next = || {
            st = st
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((st >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let mut ws = Vec::new();
        let mut bs = Vec::new();
        let mut dims = Vec::new();
        for w in widths.windows(2) {
            ws.push((0..w[0] * w[1]).map(|_| next()).collect::<Vec<_>>());
            bs.push((0..w[1]).map(|_| next() * 0.2).collect::<Vec<_>>());
            dims.push((w[1], w[0]));
        }
        (
            McDropoutMlp::new(ws.clone(), dims, bs.clone(), p).unwrap(),
            ws,
            bs,
        )
    }

    /// Plain dense forward with an explicit keep mask per hidden layer (None = no dropout).
    fn dense(ws: &[Vec<f32>], bs: &[Vec<f32>], widths: &[usize], x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        for (i, w) in widths.windows(2).enumerate() {
            let mut z = bs[i].clone();
            for o in 0..w[1] {
                for j in 0..w[0] {
                    z[o] += ws[i][o * w[0] + j] * h[j];
                }
            }
            if i + 2 < widths.len() {
                z.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            h = z;
        }
        h
    }

    #[test]
    fn zero_dropout_matches_the_dense_forward_with_zero_sigma() {
        let widths = [8, 32, 16, 6];
        let (mlp, ws, bs) = net(&widths, 0.0);
        let x: Vec<f32> = (0..8).map(|i| (i as f32 - 3.5) * 0.3).collect();
        let (mean, std) = mlp.run(&x, 5, 1, 1).unwrap();
        let want = dense(&ws, &bs, &widths, &x);
        for (m, w) in mean.iter().zip(&want) {
            assert!((m - w).abs() < 1e-5, "{m} vs {w}");
        }
        assert!(std.iter().all(|&s| s < 1e-6));
    }

    #[test]
    fn mc_mean_converges_to_the_dropout_expectation_for_one_hidden_layer() {
        // with one hidden layer the output is linear in the mask, so E[y] equals the
        // deterministic forward exactly (inverted dropout); the MC mean must approach it
        let widths = [8, 64, 4];
        let (mlp, ws, bs) = net(&widths, 0.3);
        let x: Vec<f32> = (0..8).map(|i| (i as f32) * 0.1 - 0.2).collect();
        let k = 20000;
        let (mean, std) = mlp.run(&x, k, 7, 1).unwrap();
        let want = dense(&ws, &bs, &widths, &x);
        for ((m, w), s) in mean.iter().zip(&want).zip(&std) {
            let se = s / (k as f32).sqrt();
            assert!((m - w).abs() < 5.0 * se + 1e-5, "{m} vs {w} (se {se})");
            assert!(*s > 0.0);
        }
    }

    #[test]
    fn dropout_variance_matches_the_analytic_value_for_one_hidden_layer() {
        // y = b + sum_j w_j a_j m_j / q with m_j ~ Bernoulli(q): Var y = (p / q) sum_j (w_j a_j)^2
        let widths = [8, 64, 3];
        let (mlp, ws, bs) = net(&widths, 0.3);
        let x: Vec<f32> = (0..8).map(|i| 0.4 - (i as f32) * 0.07).collect();
        let k = 40000;
        let (_, std) = mlp.run(&x, k, 3, 1).unwrap();
        let mut a = bs[0].clone();
        for o in 0..64 {
            for j in 0..8 {
                a[o] += ws[0][o * 8 + j] * x[j];
            }
            a[o] = a[o].max(0.0);
        }
        let p = mlp.p_effective();
        for o in 0..3 {
            let var: f64 = (0..64)
                .map(|j| ((ws[1][o * 64 + j] * a[j]) as f64).powi(2))
                .sum::<f64>()
                * p
                / (1.0 - p);
            let got = (std[o] as f64).powi(2);
            // the sample variance of K draws has a relative standard error of about sqrt(2/K)
            assert!((got / var - 1.0).abs() < 0.05, "var {got} vs {var}");
        }
    }

    #[test]
    fn results_do_not_depend_on_threads_or_batching() {
        let widths = [8, 48, 24, 10];
        let (mlp, _, _) = net(&widths, 0.3);
        let x: Vec<f32> = (0..5 * 8).map(|i| ((i * 7 % 11) as f32) * 0.05).collect();
        let (m1, s1) = mlp.run(&x, 50, 9, 1).unwrap();
        let (m2, s2) = mlp.run(&x, 50, 9, 2).unwrap();
        assert_eq!(m1, m2);
        assert_eq!(s1, s2);
        let (m3, _) = mlp.run(&x[8..16], 50, 9, 1).unwrap();
        // sample i's stream depends on its index: sample 1 alone is sample 0 of that call
        let (m0, _) = mlp.run(&x[..8], 50, 9, 1).unwrap();
        assert_ne!(m3, m1[10..20].to_vec());
        assert_eq!(m0, m1[..10].to_vec());
    }

    #[test]
    fn bad_shapes_are_rejected() {
        let r = McDropoutMlp::new(vec![vec![0.0; 6]], vec![(2, 3)], vec![vec![0.0; 2]], 0.3);
        assert!(r.is_err());
        let r = McDropoutMlp::new(
            vec![vec![0.0; 6], vec![0.0; 4]],
            vec![(2, 3), (2, 3)],
            vec![vec![0.0; 2], vec![0.0; 2]],
            0.3,
        );
        assert!(r.is_err());
        let (mlp, _, _) = net(&[8, 4, 2], 0.3);
        assert!(mlp.run(&[0.0; 7], 3, 0, 1).is_err());
        assert!(mlp.run(&[0.0; 8], 0, 0, 1).is_err());
    }
}
