//! Training throughput: one timed epoch of Adam minibatch steps on synthetic pairs, through
//! the same [`Stepper`] the training loop uses. `bench/keras_reference.py` times the same
//! network, data size and batch in Keras 3; `bench/compare.sh` runs both and prints the ratio.

use std::time::Instant;

use burn::tensor::Device;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::Serialize;

use crate::dataset::Columns;
use crate::error::Result;
use crate::mlp::{Mlp, MlpSpec};
use crate::preprocessing::Pairs;
use crate::training::Stepper;

/// Minibatches run before timing, so one-off allocation and kernel set-up are not counted.
const WARMUP_BATCHES: usize = 20;

#[derive(Clone, Debug, Serialize)]
pub struct BenchResult {
    pub spec: MlpSpec,
    pub samples: usize,
    pub batch_size: usize,
    pub seconds: f64,
    pub samples_per_second: f64,
}

/// One timed epoch of `spec` sized for `problem`'s network (its inputs and controls).
pub fn throughput(
    problem: &str,
    spec: &MlpSpec,
    samples: usize,
    batch_size: usize,
    device: &Device,
) -> Result<BenchResult> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut uniform = || (rng.next_u32() >> 8) as f32 / (1 << 24) as f32 * 2.0 - 1.0;
    let shape = Columns::for_problem(problem)?.shape();
    let inputs: Vec<f32> = (0..samples * shape.inputs).map(|_| uniform()).collect();
    let targets: Vec<f32> = (0..samples * shape.outputs)
        .map(|_| 0.9 * uniform())
        .collect();
    let order: Vec<u32> = (0..samples as u32).collect();
    let pairs = Pairs::scaled(&inputs, &targets, shape, &order);

    let mut stepper = Stepper::new(&Mlp::init(spec, shape, 0, device)?, 1e-7, device)?;
    let warmup = &order[..(WARMUP_BATCHES * batch_size).min(samples)];
    let batches =
        |rows: &[u32]| -> Vec<Vec<u32>> { rows.chunks(batch_size).map(<[u32]>::to_vec).collect() };
    stepper.epoch(&pairs, batches(warmup).into_iter(), 1e-4, |_, _| {});

    // `epoch` reads its mean loss back at the end, so the device has finished when it returns.
    let epoch = batches(&order);
    let started = Instant::now();
    stepper.epoch(&pairs, epoch.into_iter(), 1e-4, |_, _| {});
    let seconds = started.elapsed().as_secs_f64();
    Ok(BenchResult {
        spec: *spec,
        samples,
        batch_size,
        seconds,
        samples_per_second: samples as f64 / seconds,
    })
}
