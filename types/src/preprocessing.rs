//! The scalers that travel with a model: inputs and targets standardised with training-set
//! statistics, then the standardised targets mapped linearly onto [−1, 1] (the range of the
//! tanh output), as in the paper.

use serde::{Deserialize, Serialize};

use crate::dataset::{CONTROL_COLUMNS, INPUTS, OUTPUTS, STATE_COLUMNS};
use crate::error::{Error, Result};

/// `input' = (input − input_mean) / input_std`;
/// `target' = 2 (z − target_min) / (target_max − target_min) − 1` with
/// `z = (target − target_mean) / target_std`. Standard deviations are population ones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preprocessing {
    pub input_mean: [f64; INPUTS],
    pub input_std: [f64; INPUTS],
    pub target_mean: [f64; OUTPUTS],
    pub target_std: [f64; OUTPUTS],
    pub target_min: [f64; OUTPUTS],
    pub target_max: [f64; OUTPUTS],
}

impl Preprocessing {
    /// Fits the scalers on `rows` of row-major `inputs` (×5) and `targets` (×2).
    pub fn fit(inputs: &[f32], targets: &[f32], rows: &[u32]) -> Result<Self> {
        if rows.is_empty() {
            return Err(Error::Dataset(
                "cannot fit scalers on an empty training set".into(),
            ));
        }
        let (input_mean, input_std) = moments::<INPUTS>(inputs, rows, &STATE_COLUMNS)?;
        let (target_mean, target_std) = moments::<OUTPUTS>(targets, rows, &CONTROL_COLUMNS)?;
        let mut target_min = [f64::INFINITY; OUTPUTS];
        let mut target_max = [f64::NEG_INFINITY; OUTPUTS];
        for &r in rows {
            for c in 0..OUTPUTS {
                let z =
                    (f64::from(targets[r as usize * OUTPUTS + c]) - target_mean[c]) / target_std[c];
                target_min[c] = target_min[c].min(z);
                target_max[c] = target_max[c].max(z);
            }
        }
        Ok(Self {
            input_mean,
            input_std,
            target_mean,
            target_std,
            target_min,
            target_max,
        })
    }

    pub fn scale_input(&self, column: usize, value: f64) -> f64 {
        (value - self.input_mean[column]) / self.input_std[column]
    }

    pub fn scale_target(&self, column: usize, value: f64) -> f64 {
        let z = (value - self.target_mean[column]) / self.target_std[column];
        2.0 * (z - self.target_min[column]) / (self.target_max[column] - self.target_min[column])
            - 1.0
    }

    pub fn unscale_target(&self, column: usize, scaled: f64) -> f64 {
        let z = (scaled + 1.0) / 2.0 * (self.target_max[column] - self.target_min[column])
            + self.target_min[column];
        z * self.target_std[column] + self.target_mean[column]
    }

    /// Scales row-major `inputs` (×5) and `targets` (×2) in place.
    pub fn apply(&self, inputs: &mut [f32], targets: &mut [f32]) {
        for row in inputs.chunks_exact_mut(INPUTS) {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.scale_input(c, f64::from(*v)) as f32;
            }
        }
        for row in targets.chunks_exact_mut(OUTPUTS) {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.scale_target(c, f64::from(*v)) as f32;
            }
        }
    }
}

fn moments<const N: usize>(
    values: &[f32],
    rows: &[u32],
    names: &[&str; N],
) -> Result<([f64; N], [f64; N])> {
    let n = rows.len() as f64;
    let mut mean = [0.0; N];
    for &r in rows {
        for (c, m) in mean.iter_mut().enumerate() {
            *m += f64::from(values[r as usize * N + c]);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    // Two passes: the buffer is in memory and this avoids the cancellation of sum-of-squares.
    let mut var = [0.0; N];
    for &r in rows {
        for (c, v) in var.iter_mut().enumerate() {
            let d = f64::from(values[r as usize * N + c]) - mean[c];
            *v += d * d;
        }
    }
    let mut std = [0.0; N];
    for c in 0..N {
        std[c] = (var[c] / n).sqrt();
        if std[c] == 0.0 || !std[c].is_finite() {
            return Err(Error::Dataset(format!(
                "column `{}` is constant ({}) over the training set, so it cannot be standardised",
                names[c], mean[c]
            )));
        }
    }
    Ok((mean, std))
}
