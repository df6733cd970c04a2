//! The scalers that travel with a model: inputs and targets standardised with training-set
//! statistics, then the standardised targets mapped linearly onto [−1, 1] (the range of the
//! tanh output), as in the paper.

use serde::{Deserialize, Serialize};

use crate::dataset::Columns;
use crate::error::{Error, Result};
use crate::features::FeatureMap;
use crate::mlp::NetworkShape;

/// `input' = (input − input_mean) / input_std`;
/// `target' = 2 (z − target_min) / (target_max − target_min) − 1` with
/// `z = (target − target_mean) / target_std`. Standard deviations are population ones. One
/// value per input ([`Columns::inputs`]) and per output ([`Columns::outputs`]).
///
/// With `features` the raw input (state, then goal) is first mapped to GCImOpt's features
/// ([`FeatureMap`]) and the input scalers hold one value per feature.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preprocessing {
    pub input_mean: Vec<f64>,
    pub input_std: Vec<f64>,
    pub target_mean: Vec<f64>,
    pub target_std: Vec<f64>,
    pub target_min: Vec<f64>,
    pub target_max: Vec<f64>,
    /// The input features applied before the input scalers; `None`: the raw input is scaled
    /// as it is (every card written before features).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureMap>,
}

impl Preprocessing {
    /// Fits the scalers on `rows` of row-major `inputs` and `targets`, one value per column of
    /// `columns`' inputs and outputs.
    pub fn fit(inputs: &[f32], targets: &[f32], rows: &[u32], columns: &Columns) -> Result<Self> {
        if rows.is_empty() {
            return Err(Error::Dataset(
                "cannot fit scalers on an empty training set".into(),
            ));
        }
        let outputs = columns.outputs();
        let input_names = columns.inputs();
        let fixed: Vec<bool> = (0..input_names.len())
            .map(|c| columns.is_fixed_input(c))
            .collect();
        let (input_mean, input_std) = moments(inputs, rows, &input_names, &fixed)?;
        let (target_mean, target_std) =
            moments(targets, rows, &outputs, &vec![false; outputs.len()])?;
        let width = outputs.len();
        let mut target_min = vec![f64::INFINITY; width];
        let mut target_max = vec![f64::NEG_INFINITY; width];
        for &r in rows {
            for c in 0..width {
                let z =
                    (f64::from(targets[r as usize * width + c]) - target_mean[c]) / target_std[c];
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
            features: None,
        })
    }

    /// These scalers with the input scalers refitted on `raw`, a sample of the raw training
    /// inputs the network will see (row-major: the state, then the goal), through `features`
    /// where given. Training batches that are made as they are drawn (relabelled goals,
    /// features) are scaled by these.
    pub fn refit_inputs(
        mut self,
        features: Option<FeatureMap>,
        raw: &[f64],
        columns: &Columns,
    ) -> Result<Self> {
        let raw_width = columns.shape().inputs;
        let (names, fixed) = match &features {
            Some(f) => {
                f.validate()?;
                (f.names.clone(), f.fixed(columns))
            }
            None => (
                columns.inputs(),
                (0..raw_width).map(|c| columns.is_fixed_input(c)).collect(),
            ),
        };
        let width = names.len();
        let rows = raw.len() / raw_width;
        if rows == 0 {
            return Err(Error::Dataset(
                "cannot fit input scalers on an empty sample".into(),
            ));
        }
        let mut values = vec![0.0f32; rows * width];
        for (row, dest) in raw
            .chunks_exact(raw_width)
            .zip(values.chunks_exact_mut(width))
        {
            match &features {
                Some(f) => {
                    let mut out = vec![0.0f64; width];
                    f.apply(row, &mut out);
                    dest.iter_mut().zip(&out).for_each(|(d, v)| *d = *v as f32);
                }
                None => dest.iter_mut().zip(row).for_each(|(d, v)| *d = *v as f32),
            }
        }
        let all: Vec<u32> = (0..rows as u32).collect();
        let (mean, std) = moments(&values, &all, &names, &fixed)?;
        self.input_mean = mean;
        self.input_std = std;
        self.features = features;
        Ok(self)
    }

    /// Values of the raw input the scalers take: the state, then the goal where goals are
    /// sampled (with features, what the feature map reads).
    pub fn raw_inputs(&self) -> usize {
        self.features
            .as_ref()
            .map_or(self.input_mean.len(), FeatureMap::raw_width)
    }

    /// Whether these scalers take the raw inputs and give the outputs of `raw` (a problem's
    /// [`Columns::shape`]) and are whole: with features, one input scaler per feature.
    pub fn takes(&self, raw: NetworkShape) -> bool {
        if let Some(f) = &self.features
            && f.validate().is_err()
        {
            return false;
        }
        self.raw_inputs() == raw.inputs
            && self.fits(NetworkShape {
                inputs: self.input_mean.len(),
                outputs: raw.outputs,
            })
    }

    /// The network's scaled input for one raw input (at least [`Preprocessing::raw_inputs`]
    /// values; the first are taken), written into `out` ([`Preprocessing::shape`]'s inputs).
    pub fn scale_inputs(&self, raw: &[f64], out: &mut [f64]) {
        match &self.features {
            Some(f) => f.apply(raw, out),
            None => out.copy_from_slice(&raw[..out.len()]),
        }
        for (c, v) in out.iter_mut().enumerate() {
            *v = self.scale_input(c, *v);
        }
    }

    /// The network shape these scalers are for.
    pub fn shape(&self) -> NetworkShape {
        NetworkShape {
            inputs: self.input_mean.len(),
            outputs: self.target_mean.len(),
        }
    }

    /// Whether every scaler has one value per input or per output of `shape`.
    pub fn fits(&self, shape: NetworkShape) -> bool {
        [&self.input_mean, &self.input_std]
            .iter()
            .all(|v| v.len() == shape.inputs)
            && [
                &self.target_mean,
                &self.target_std,
                &self.target_min,
                &self.target_max,
            ]
            .iter()
            .all(|v| v.len() == shape.outputs)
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

    /// Scales row-major `inputs` and `targets` (of [`Preprocessing::shape`]) in place; only
    /// for scalers without features, whose inputs keep their width.
    pub fn apply(&self, inputs: &mut [f32], targets: &mut [f32]) {
        let shape = self.shape();
        for row in inputs.chunks_exact_mut(shape.inputs) {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.scale_input(c, f64::from(*v)) as f32;
            }
        }
        self.apply_targets(targets);
    }

    /// Scales row-major `targets` in place.
    pub fn apply_targets(&self, targets: &mut [f32]) {
        let shape = self.shape();
        for row in targets.chunks_exact_mut(shape.outputs) {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.scale_target(c, f64::from(*v)) as f32;
            }
        }
    }
}

/// Mean and population standard deviation of each of the `names.len()` columns of row-major
/// `values` over `rows`. A constant column is refused, unless `fixed` says the problem makes
/// it so (a goal component of one value, the cart-pole's goal velocities): its standard
/// deviation is then 1, so it is centred to 0 and carries nothing, as it has nothing to say.
fn moments(
    values: &[f32],
    rows: &[u32],
    names: &[String],
    fixed: &[bool],
) -> Result<(Vec<f64>, Vec<f64>)> {
    let (n, width) = (rows.len() as f64, names.len());
    let mut mean = vec![0.0; width];
    for &r in rows {
        for (c, m) in mean.iter_mut().enumerate() {
            *m += f64::from(values[r as usize * width + c]);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    // Two passes: the buffer is in memory and this avoids the cancellation of sum-of-squares.
    let mut var = vec![0.0; width];
    for &r in rows {
        for (c, v) in var.iter_mut().enumerate() {
            let d = f64::from(values[r as usize * width + c]) - mean[c];
            *v += d * d;
        }
    }
    let mut std = vec![0.0; width];
    for c in 0..width {
        std[c] = (var[c] / n).sqrt();
        if std[c] == 0.0 && fixed[c] {
            std[c] = 1.0;
        } else if std[c] == 0.0 || !std[c].is_finite() {
            return Err(Error::Dataset(format!(
                "column `{}` is constant ({}) over the training set, so it cannot be standardised",
                names[c], mean[c]
            )));
        }
    }
    Ok((mean, std))
}
