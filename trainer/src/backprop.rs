//! Backpropagation and Adam written out for the CPU.
//!
//! On the flex backend a minibatch step of a small network is bound by per-operation cost
//! (an allocation and an autodiff graph node per tensor operation, about 60 of them per step
//! for 100-3) and its matmuls below 192³ multiply-adds run on one thread, so the CPU training
//! loop runs this instead: the same network, loss and Adam update as burn's autodiff and
//! `AdamConfig` (the tests compare them), on preallocated buffers, with the minibatch split
//! by rows across the rayon pool and every product on gemm's kernels.

use rayon::prelude::*;

use crate::mlp::{Activation, DenseLayer, NetworkShape};

/// Work below which a minibatch is not split further: a share costs a thread hand-over
/// (microseconds, a scheduler slice when the cores are busy with something else), so each
/// must carry a few milliseconds of products (multiply-adds, forward and backward).
const MIN_MULTIPLY_ADDS_PER_SHARE: usize = 8 << 20;
/// Nor into shares thinner than this, where gemm's kernels lose their efficiency.
const MIN_ROWS_PER_SHARE: usize = 64;

/// burn's Adam defaults (β₁, β₂), which the autodiff path uses too.
const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;

/// A dense layer's place in the flat parameter vector: weight `[inputs, outputs]` row-major,
/// then the bias.
#[derive(Clone, Copy, Debug)]
struct Slot {
    inputs: usize,
    outputs: usize,
    offset: usize,
}

impl Slot {
    fn weights(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.inputs * self.outputs
    }

    fn bias(&self) -> std::ops::Range<usize> {
        let start = self.offset + self.inputs * self.outputs;
        start..start + self.outputs
    }
}

/// One share of a minibatch: its activations and deltas, and the gradient of its rows.
struct Share {
    /// Output of every layer, `rows × outputs` row-major, input layer first.
    activations: Vec<Vec<f32>>,
    /// Deltas (∂loss/∂pre-activation) of the layer being differentiated and the one below.
    delta: Vec<f32>,
    delta_below: Vec<f32>,
    gradient: Vec<f32>,
    squared_error: f64,
}

/// The network's parameters, their Adam moments, and the buffers of a step.
pub struct CpuStepper {
    activation: Activation,
    slots: Vec<Slot>,
    parameters: Vec<f32>,
    moment_1: Vec<f32>,
    moment_2: Vec<f32>,
    /// Adam's step count t.
    time: i32,
    epsilon: f32,
    /// Buffers for the largest minibatch seen; the first `active` hold the current one.
    shares: Vec<Share>,
    rows_per_share: usize,
    active: usize,
}

impl CpuStepper {
    /// Values per row of a minibatch's inputs and targets: the first layer's inputs, the
    /// last one's outputs.
    fn shape(&self) -> NetworkShape {
        NetworkShape {
            inputs: self.slots.first().map_or(0, |s| s.inputs),
            outputs: self.slots.last().map_or(0, |s| s.outputs),
        }
    }

    /// `layers` input layer first, as [`crate::mlp::Mlp::layers`] gives them.
    pub fn new(layers: Vec<DenseLayer>, activation: Activation, adam_epsilon: f32) -> Self {
        let mut slots = Vec::with_capacity(layers.len());
        let mut parameters = Vec::new();
        for l in layers {
            slots.push(Slot {
                inputs: l.inputs,
                outputs: l.outputs,
                offset: parameters.len(),
            });
            parameters.extend_from_slice(&l.weight);
            parameters.extend_from_slice(&l.bias);
        }
        let n = parameters.len();
        Self {
            activation,
            slots,
            parameters,
            moment_1: vec![0.0; n],
            moment_2: vec![0.0; n],
            time: 0,
            epsilon: adam_epsilon,
            shares: Vec::new(),
            rows_per_share: 0,
            active: 0,
        }
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// The current weights, input layer first.
    pub fn layers(&self) -> Vec<DenseLayer> {
        self.slots
            .iter()
            .map(|s| DenseLayer {
                inputs: s.inputs,
                outputs: s.outputs,
                weight: self.parameters[s.weights()].to_vec(),
                bias: self.parameters[s.bias()].to_vec(),
            })
            .collect()
    }

    /// One Adam update on the minibatch `inputs` (rows × the network's inputs) → `targets`
    /// (rows × its outputs) for the mean squared error over all its values; returns that loss
    /// before the update.
    pub fn step(&mut self, inputs: &[f32], targets: &[f32], learning_rate: f64) -> f32 {
        let NetworkShape { inputs: n, outputs } = self.shape();
        let rows = inputs.len() / n;
        debug_assert_eq!(targets.len(), rows * outputs);
        self.gradient(inputs, targets);
        let squared_error: f64 = self.shares[..self.active]
            .iter()
            .map(|s| s.squared_error)
            .sum();
        self.adam(learning_rate as f32);
        (squared_error / (rows * outputs) as f64) as f32
    }

    /// Fills each share's gradient (their sum is the minibatch's) and squared error.
    fn gradient(&mut self, inputs: &[f32], targets: &[f32]) {
        let NetworkShape { inputs: n, outputs } = self.shape();
        let rows = inputs.len() / n;
        // Forward, ∂W and the deltas below: three products per layer.
        let work = 3
            * rows
            * self
                .slots
                .iter()
                .map(|s| s.inputs * s.outputs)
                .sum::<usize>();
        let wanted = (rows / MIN_ROWS_PER_SHARE)
            .min(work / MIN_MULTIPLY_ADDS_PER_SHARE)
            .clamp(1, rayon::current_num_threads());
        let rows_per_share = rows.div_ceil(wanted);
        self.active = rows.div_ceil(rows_per_share);
        if self.shares.len() < self.active || self.rows_per_share < rows_per_share {
            self.allocate(
                self.active.max(self.shares.len()),
                rows_per_share.max(self.rows_per_share),
            );
        }
        // The loss is a mean over every value of the whole minibatch.
        let scale = 2.0 / (rows * outputs) as f32;
        let (slots, parameters, activation) = (&self.slots, &self.parameters, self.activation);
        self.shares[..self.active]
            .par_iter_mut()
            .zip(inputs.par_chunks(rows_per_share * n))
            .zip(targets.par_chunks(rows_per_share * outputs))
            .for_each(|((share, x), t)| {
                share.run(slots, parameters, activation, x, t, scale);
            });
    }

    fn allocate(&mut self, shares: usize, rows_per_share: usize) {
        let widest = self.slots.iter().map(|s| s.outputs.max(s.inputs)).max();
        let widest = widest.unwrap_or(self.shape().outputs);
        self.rows_per_share = rows_per_share;
        self.shares = (0..shares)
            .map(|_| Share {
                activations: self
                    .slots
                    .iter()
                    .map(|s| vec![0.0; rows_per_share * s.outputs])
                    .collect(),
                delta: vec![0.0; rows_per_share * widest],
                delta_below: vec![0.0; rows_per_share * widest],
                gradient: vec![0.0; self.parameters.len()],
                squared_error: 0.0,
            })
            .collect();
    }

    /// burn's Adam: m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g²,
    /// p ← p − lr·m·√(1−β₂ᵗ)/(1−β₁ᵗ) / (√v + ε√(1−β₂ᵗ)).
    fn adam(&mut self, learning_rate: f32) {
        self.time += 1;
        let correction_2 = (1.0 - BETA_2.powi(self.time)).sqrt();
        let step = learning_rate * correction_2 / (1.0 - BETA_1.powi(self.time));
        let epsilon = self.epsilon * correction_2;
        // The first share's gradient becomes the sum of all, chunk by chunk, in a fixed order
        // (so a seeded run repeats bit for bit).
        const CHUNK: usize = 16 * 1024;
        let (sum, others) = self.shares[..self.active]
            .split_first_mut()
            .expect("a step has at least one share");
        let others = &*others;
        sum.gradient
            .par_chunks_mut(CHUNK)
            .zip(self.parameters.par_chunks_mut(CHUNK))
            .zip(self.moment_1.par_chunks_mut(CHUNK))
            .zip(self.moment_2.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(chunk, (((g, p), m), v))| {
                let start = chunk * CHUNK;
                for other in others {
                    let o = &other.gradient[start..start + g.len()];
                    g.iter_mut().zip(o).for_each(|(g, o)| *g += o);
                }
                for (((g, p), m), v) in g.iter().zip(p).zip(m).zip(v) {
                    *m = BETA_1 * *m + (1.0 - BETA_1) * g;
                    *v = BETA_2 * *v + (1.0 - BETA_2) * g * g;
                    *p -= step * *m / (v.sqrt() + epsilon);
                }
            });
    }
}

impl Share {
    /// Forward and backward over this share's rows.
    fn run(
        &mut self,
        slots: &[Slot],
        parameters: &[f32],
        activation: Activation,
        x: &[f32],
        t: &[f32],
        scale: f32,
    ) {
        let rows = x.len() / slots[0].inputs;
        let last = slots.len() - 1;
        for (l, slot) in slots.iter().enumerate() {
            let (below, here) = self.activations.split_at_mut(l);
            let input = if l == 0 {
                x
            } else {
                &below[l - 1][..rows * slot.inputs]
            };
            let out = &mut here[0][..rows * slot.outputs];
            product(
                out,
                (rows, slot.outputs),
                Operand::rows(input, slot.inputs),
                Operand::rows(&parameters[slot.weights()], slot.outputs),
                slot.inputs,
            );
            let bias = &parameters[slot.bias()];
            for row in out.chunks_exact_mut(slot.outputs) {
                for (z, b) in row.iter_mut().zip(bias) {
                    *z += b;
                }
            }
            if l == last {
                out.iter_mut().for_each(|z| *z = z.tanh());
            } else {
                activate(activation, out);
            }
        }

        // ∂loss/∂z at the output: scale·(y − t)·(1 − y²) through tanh.
        let outputs = slots[last].outputs;
        let y = &self.activations[last][..rows * outputs];
        let mut squared_error = 0.0f64;
        let delta = &mut self.delta[..rows * outputs];
        for ((d, y), t) in delta.iter_mut().zip(y).zip(t) {
            let e = y - t;
            squared_error += f64::from(e * e);
            *d = scale * e * (1.0 - y * y);
        }
        self.squared_error = squared_error;

        for (l, slot) in slots.iter().enumerate().rev() {
            let input = if l == 0 {
                x
            } else {
                &self.activations[l - 1][..rows * slot.inputs]
            };
            let delta = &self.delta[..rows * slot.outputs];
            let (weights, bias) = self.gradient[slot.offset..slot.bias().end]
                .split_at_mut(slot.inputs * slot.outputs);
            // ∂W = inputᵀ · δ, ∂b = Σ_rows δ.
            product(
                weights,
                (slot.inputs, slot.outputs),
                Operand::transposed(input, slot.inputs),
                Operand::rows(delta, slot.outputs),
                rows,
            );
            bias.fill(0.0);
            for row in delta.chunks_exact(slot.outputs) {
                for (b, d) in bias.iter_mut().zip(row) {
                    *b += d;
                }
            }
            if l == 0 {
                break;
            }
            // δ below = (δ · Wᵀ) ⊙ act'(its output).
            let below = &mut self.delta_below[..rows * slot.inputs];
            product(
                below,
                (rows, slot.inputs),
                Operand::rows(delta, slot.outputs),
                Operand::transposed(&parameters[slot.weights()], slot.outputs),
                slot.outputs,
            );
            derivative(activation, below, input);
            std::mem::swap(&mut self.delta, &mut self.delta_below);
        }
    }
}

/// The hidden activation in place.
fn activate(activation: Activation, z: &mut [f32]) {
    match activation {
        Activation::Relu => z.iter_mut().for_each(|z| *z = z.max(0.0)),
        // ln(1 + eᶻ) without overflow.
        Activation::Softplus => z
            .iter_mut()
            .for_each(|z| *z = z.max(0.0) + ln_1p_unit(exp_non_positive(-z.abs()))),
    }
}

/// Multiplies `delta` by the activation's derivative, written in terms of its output `a`:
/// ReLU 1 where a > 0; softplus σ(z) = 1 − e⁻ᵃ.
fn derivative(activation: Activation, delta: &mut [f32], a: &[f32]) {
    match activation {
        // A select, not a branch, so that it vectorises.
        Activation::Relu => delta
            .iter_mut()
            .zip(a)
            .for_each(|(d, a)| *d = if *a > 0.0 { *d } else { 0.0 }),
        // a ≥ ln 2 > 0, so e⁻ᵃ ≤ ½ and 1 − e⁻ᵃ loses no digits.
        Activation::Softplus => delta
            .iter_mut()
            .zip(a)
            .for_each(|(d, a)| *d *= 1.0 - exp_non_positive(-a)),
    }
}

/// eˣ for x ≤ 0 in straight-line arithmetic, so that a loop over a slice vectorises (libm's
/// `expf` is a call per element, and softplus's two of them per unit cost more than the matrix
/// products of a step). Relative error below 3e-7 on [−87, 0]; below that it returns e⁻⁸⁷
/// (≈ 1.6e-38), which every caller adds to something of order one. No `mul_add`: without FMA
/// in the target's baseline it is a libm call.
#[inline(always)]
fn exp_non_positive(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n·LN2_HI is exact for |n| < 2¹⁰ (Cody and Waite).
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding it rounds to the nearest integer and leaves that integer in the low bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let shifted = x * LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Cephes expf's minimax polynomial on |r| ≤ ln2/2.
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e_r = p * (r * r) + r + 1.0;
    let exponent = (shifted.to_bits() as i32 - ROUND.to_bits() as i32 + 127) as u32;
    e_r * f32::from_bits(exponent << 23)
}

/// ln(1 + t) for t in [0, 1], as 2·atanh(s) with s = t / (2 + t) ≤ ⅓, by the odd series up to
/// s¹³ (the first term left out is below 2e-8 of the sum): straight-line arithmetic, like
/// [`exp_non_positive`], and exact in relative terms as t → 0.
#[inline(always)]
fn ln_1p_unit(t: f32) -> f32 {
    let s = t / (2.0 + t);
    let s2 = s * s;
    let series =
        (((((s2 / 13.0 + 1.0 / 11.0) * s2 + 1.0 / 9.0) * s2 + 1.0 / 7.0) * s2 + 1.0 / 5.0) * s2
            + 1.0 / 3.0)
            * s2
            + 1.0;
    2.0 * s * series
}

/// A matrix operand over a slice: `Operand::rows(data, cols)` reads `data` as a row-major
/// matrix with `cols` columns, `Operand::transposed(data, cols)` as the transpose of one.
#[derive(Clone, Copy)]
struct Operand<'a> {
    data: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Operand<'a> {
    fn rows(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: cols,
        }
    }

    /// Whether a `rows × cols` matrix read this way stays inside `data`.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0
            || cols == 0
            || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
}

/// `out (m × n, row-major) = lhs (m × k) · rhs (k × n)` on gemm's kernels on this thread
/// (the caller spreads the work over threads).
fn product(out: &mut [f32], (m, n): (usize, usize), lhs: Operand<'_>, rhs: Operand<'_>, k: usize) {
    assert!(out.len() >= m * n && lhs.fits(m, k) && rhs.fits(k, n));
    // SAFETY: the assertion keeps every index gemm forms (i·rs + j·cs over the stated
    // shapes) inside the slices, and `out` is borrowed mutably, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::{Mlp, MlpSpec, QUADCOPTER};
    use burn::tensor::Device;

    const INPUTS: usize = QUADCOPTER.inputs;
    const OUTPUTS: usize = QUADCOPTER.outputs;

    fn stepper(units: usize, layers: usize, activation: Activation) -> CpuStepper {
        let spec = MlpSpec {
            units,
            layers,
            activation,
        };
        let mlp = Mlp::init(&spec, QUADCOPTER, 7, &Device::flex()).unwrap();
        CpuStepper::new(mlp.layers(), activation, 1e-7)
    }

    /// Inputs of the scale the standardised states have, targets inside tanh's range.
    fn batch(rows: usize) -> (Vec<f32>, Vec<f32>) {
        let x = (0..rows * INPUTS)
            .map(|i| (i as f32 * 0.731).sin() * 1.5)
            .collect();
        let t = (0..rows * OUTPUTS)
            .map(|i| (i as f32 * 0.377).cos() * 0.8)
            .collect();
        (x, t)
    }

    /// ∂loss/∂parameters of the whole minibatch, and the loss.
    fn gradient(s: &mut CpuStepper, x: &[f32], t: &[f32]) -> (Vec<f64>, f64) {
        s.gradient(x, t);
        let mut g = vec![0.0f64; s.parameters.len()];
        for share in &s.shares[..s.active] {
            for (g, v) in g.iter_mut().zip(&share.gradient) {
                *g += f64::from(*v);
            }
        }
        let error: f64 = s.shares[..s.active].iter().map(|s| s.squared_error).sum();
        (g, error / t.len() as f64)
    }

    #[test]
    fn the_gradient_matches_central_differences_of_the_loss() {
        // ReLU's loss has a kink wherever a unit of a row changes sign: fewer rows and a
        // smaller h keep the differences from straddling one.
        for (activation, rows, h) in [
            (Activation::Softplus, 150, 1e-2f32),
            (Activation::Relu, 24, 1e-4),
        ] {
            let (x, t) = batch(rows);
            let mut s = stepper(12, 2, activation);
            let (g, _) = gradient(&mut s, &x, &t);
            let base = s.parameters.clone();
            // A spread of weights and biases, each on its own. The loss is f32, so h is large
            // enough that rounding (≈1e-7·loss/h) stays under the tolerance.
            let mut checked = 0;
            for i in (0..base.len()).step_by(7) {
                let mut at = |p: f32| {
                    s.parameters.clone_from(&base);
                    s.parameters[i] = p;
                    gradient(&mut s, &x, &t).1
                };
                let numeric = (at(base[i] + h) - at(base[i] - h)) / (2.0 * f64::from(h));
                let tolerance = 2e-4 + 2e-2 * g[i].abs();
                assert!(
                    (numeric - g[i]).abs() < tolerance,
                    "{activation}: parameter {i}: analytic {} vs central difference {numeric}",
                    g[i]
                );
                checked += 1;
            }
            assert!(checked > 30);
            assert!(
                g.iter().any(|g| g.abs() > 1e-2),
                "a gradient worth checking"
            );
        }
    }

    #[test]
    fn splitting_the_minibatch_over_threads_changes_nothing_but_rounding() {
        let (x, t) = batch(512);
        let with_threads = |n: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap();
            pool.install(|| {
                let mut s = stepper(100, 3, Activation::Relu);
                let (g, loss) = gradient(&mut s, &x, &t);
                (g, loss, s.active)
            })
        };
        let (one, loss_one, shares_one) = with_threads(1);
        let (four, loss_four, shares_four) = with_threads(4);
        assert_eq!(shares_one, 1);
        assert!(shares_four > 1, "{shares_four} shares on 4 threads");
        assert!((loss_one - loss_four).abs() < 1e-6 * loss_one);
        for (i, (a, b)) in one.iter().zip(&four).enumerate() {
            assert!((a - b).abs() < 1e-6 + 1e-4 * a.abs(), "{i}: {a} vs {b}");
        }
        // A short last minibatch reuses the buffers of the long ones.
        let mut s = stepper(100, 3, Activation::Relu);
        s.step(&x, &t, 1e-3);
        let (short_x, short_t) = batch(70);
        let loss = s.step(&short_x, &short_t, 1e-3);
        assert!(loss.is_finite() && s.active <= s.shares.len());
    }

    #[test]
    fn the_vectorised_exp_and_ln_1p_match_libm() {
        let mut worst_exp = 0.0f64;
        let mut worst_ln = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let exact = f64::from(x).exp();
            worst_exp = worst_exp.max((f64::from(exp_non_positive(x)) - exact).abs() / exact);
            let t = i as f32 / 200_000.0;
            let exact = f64::from(t).ln_1p();
            if t > 0.0 {
                worst_ln = worst_ln.max((f64::from(ln_1p_unit(t)) - exact).abs() / exact);
            }
        }
        assert!(worst_exp < 3e-7, "exp: relative error {worst_exp:e}");
        assert!(worst_ln < 3e-7, "ln_1p: relative error {worst_ln:e}");
        assert_eq!(ln_1p_unit(0.0), 0.0);
        assert!(exp_non_positive(-1e4) > 0.0 && exp_non_positive(-1e4) < 1e-37);
        assert_eq!(exp_non_positive(0.0), 1.0);
        // Softplus through them, against ln(1 + eᶻ) in f64, over the range a layer sees.
        let mut z: Vec<f32> = (-4000..=4000).map(|i| i as f32 * 0.01).collect();
        let exact: Vec<f64> = z.iter().map(|&z| f64::from(z).exp().ln_1p()).collect();
        activate(Activation::Softplus, &mut z);
        for (a, e) in z.iter().zip(&exact) {
            assert!((f64::from(*a) - e).abs() <= 4e-7 * e, "softplus {a} vs {e}");
        }
    }
}
