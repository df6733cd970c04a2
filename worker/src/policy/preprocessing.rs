//! The scalers that travel with a model: inputs and targets standardised with training-set
//! statistics, then the standardised targets mapped linearly onto [−1, 1] (the range of the
//! tanh output), as in the paper. Fitting them is the trainer's
//! (`fleet_types::preprocessing::fit`); applying them is here, where the worker's warm
//! starts and the evaluation fly the law.

use serde::{Deserialize, Serialize};

use super::features::FeatureMap;
use super::mlp::NetworkShape;

/// `input' = (input − input_mean) / input_std`;
/// `target' = 2 (z − target_min) / (target_max − target_min) − 1` with
/// `z = (target − target_mean) / target_std`. Standard deviations are population ones. One
/// value per input (`fleet_types::dataset::Columns::inputs`) and per output (`Columns::outputs`).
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
    /// Values of the raw input the scalers take: the state, then the goal where goals are
    /// sampled (with features, what the feature map reads).
    pub fn raw_inputs(&self) -> usize {
        self.features
            .as_ref()
            .map_or(self.input_mean.len(), FeatureMap::raw_width)
    }

    /// Whether these scalers take the raw inputs and give the outputs of `raw` (a problem's
    /// `Columns::shape`) and are whole: with features, one input scaler per feature.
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
