//! The scalers that travel with a model: inputs and targets standardised with training-set
//! statistics, then the standardised targets mapped linearly onto [−1, 1] (the range of the
//! tanh output), as in the paper.

use serde::{Deserialize, Serialize};

use crate::dataset::{CONTROL_COLUMNS, Dataset, INPUTS, OUTPUTS, STATE_COLUMNS, Subset};
use crate::error::{Result, TrainerError};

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
            return Err(TrainerError::Dataset(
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

    fn apply(&self, inputs: &mut [f32], targets: &mut [f32]) {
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
            return Err(TrainerError::Dataset(format!(
                "column `{}` is constant ({}) over the training set, so it cannot be standardised",
                names[c], mean[c]
            )));
        }
    }
    Ok((mean, std))
}

/// A dataset whose pairs have been transformed in place by scalers fitted on its training
/// subset: the form every grid cell of a sweep trains on, so it is prepared once.
#[derive(Debug)]
pub struct PreparedDataset {
    dataset: Dataset,
    preprocessing: Preprocessing,
    train: Vec<u32>,
    validation: Vec<u32>,
    test: Vec<u32>,
}

impl PreparedDataset {
    pub fn new(mut dataset: Dataset) -> Result<Self> {
        let train = dataset.rows(Subset::Train);
        let preprocessing = Preprocessing::fit(dataset.inputs(), dataset.targets(), &train)?;
        let (inputs, targets) = dataset.buffers_mut();
        preprocessing.apply(inputs, targets);
        Ok(Self {
            validation: dataset.rows(Subset::Validation),
            test: dataset.rows(Subset::Test),
            train,
            dataset,
            preprocessing,
        })
    }

    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    pub fn preprocessing(&self) -> &Preprocessing {
        &self.preprocessing
    }

    /// Scaled pairs of a subset.
    pub fn pairs(&self, subset: Subset) -> Pairs<'_> {
        Pairs {
            inputs: self.dataset.inputs(),
            targets: self.dataset.targets(),
            rows: match subset {
                Subset::Train => &self.train,
                Subset::Validation => &self.validation,
                Subset::Test => &self.test,
            },
        }
    }
}

/// Selected rows of row-major pair buffers: what the training loop consumes.
#[derive(Clone, Copy, Debug)]
pub struct Pairs<'a> {
    pub inputs: &'a [f32],
    pub targets: &'a [f32],
    pub rows: &'a [u32],
}

impl Pairs<'_> {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Copies `rows` into contiguous row-major buffers (inputs, targets).
    pub(crate) fn gather(&self, rows: &[u32]) -> (Vec<f32>, Vec<f32>) {
        let mut inputs = Vec::with_capacity(rows.len() * INPUTS);
        let mut targets = Vec::with_capacity(rows.len() * OUTPUTS);
        for &r in rows {
            let r = r as usize;
            inputs.extend_from_slice(&self.inputs[r * INPUTS..(r + 1) * INPUTS]);
            targets.extend_from_slice(&self.targets[r * OUTPUTS..(r + 1) * OUTPUTS]);
        }
        (inputs, targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (Vec<f32>, Vec<f32>) {
        let mut inputs = Vec::new();
        let mut targets = Vec::new();
        for i in 0..50 {
            let f = i as f32;
            inputs.extend([f, -2.0 * f + 3.0, (f * 0.3).sin(), f * f, 0.01 * f - 0.2]);
            targets.extend([4.0 + (f * 0.1).cos(), 30.0 * (f * 0.05).tanh() - 5.0]);
        }
        (inputs, targets)
    }

    #[test]
    fn scalers_round_trip_and_hit_the_stated_ranges() {
        let (mut inputs, mut targets) = sample();
        let rows: Vec<u32> = (0..50).collect();
        let p = Preprocessing::fit(&inputs, &targets, &rows).unwrap();
        let raw_targets = targets.clone();
        p.apply(&mut inputs, &mut targets);
        for c in 0..INPUTS {
            let col: Vec<f64> = inputs
                .iter()
                .skip(c)
                .step_by(INPUTS)
                .map(|v| f64::from(*v))
                .collect();
            let mean = col.iter().sum::<f64>() / 50.0;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 50.0;
            assert!(
                mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5,
                "input {c}: {mean} {var}"
            );
        }
        for c in 0..OUTPUTS {
            let col = targets.iter().skip(c).step_by(OUTPUTS);
            let (lo, hi) = col.fold((f32::MAX, f32::MIN), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
            assert!(
                (lo + 1.0).abs() < 1e-6 && (hi - 1.0).abs() < 1e-6,
                "target {c}: {lo} {hi}"
            );
        }
        for (i, (scaled, raw)) in targets.iter().zip(&raw_targets).enumerate() {
            let back = p.unscale_target(i % OUTPUTS, f64::from(*scaled));
            assert!((back - f64::from(*raw)).abs() < 1e-5 * f64::from(raw.abs()).max(1.0));
            let again = p.scale_target(i % OUTPUTS, p.unscale_target(i % OUTPUTS, 0.37));
            assert!((again - 0.37).abs() < 1e-12);
        }
    }

    #[test]
    fn statistics_come_from_the_given_rows_only() {
        let (inputs, targets) = sample();
        let first: Vec<u32> = (0..25).collect();
        let all: Vec<u32> = (0..50).collect();
        let a = Preprocessing::fit(&inputs, &targets, &first).unwrap();
        let b = Preprocessing::fit(&inputs, &targets, &all).unwrap();
        assert!((a.input_mean[0] - 12.0).abs() < 1e-12);
        assert!((b.input_mean[0] - 24.5).abs() < 1e-12);
    }

    #[test]
    fn constant_column_is_refused_by_name() {
        let (mut inputs, targets) = sample();
        for row in inputs.chunks_exact_mut(INPUTS) {
            row[4] = 0.5;
        }
        let rows: Vec<u32> = (0..50).collect();
        let err = Preprocessing::fit(&inputs, &targets, &rows)
            .unwrap_err()
            .to_string();
        assert!(err.contains("`theta`"), "{err}");
    }
}
