//! A trained cell on disk, the format both sides read without burn:
//!
//! - `model.safetensors`: `hidden.{i}.weight` `[units, inputs]`, `hidden.{i}.bias`,
//!   `output.weight` `[2, units]`, `output.bias`, float32, in `torch.nn.Linear` layout
//!   (`y = x Wᵀ + b`), readable by numpy / PyTorch with no code of ours;
//! - `model.json`: the problem, architecture (input and output columns) and scalers
//!   ([`ModelCard`]), enough to rebuild the policy; a card without `problem` (written before
//!   problems were data) is the quadcopter's;
//! - `model.bpk`: the same parameters as a burn record (burnpack; the trainer's alone);
//! - `training.json`: the run ([`TrainingReport`]): settings, range-test curve, epoch history,
//!   test metrics.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::dataset::{Columns, DatasetSummary, default_problem};
use crate::error::{Error, Result};
use crate::evaluation::law::NetworkLaw;
use crate::lr_finder::LrFinding;
use crate::metrics::TestMetrics;
use crate::mlp::{Activation, DenseLayer, MlpSpec};
use crate::preprocessing::Preprocessing;
use crate::training::{EpochMetrics, StopReason, TrainSettings, TrainingTry};

pub const SAFETENSORS_FILE: &str = "model.safetensors";
pub const CARD_FILE: &str = "model.json";
pub const RECORD_FILE: &str = "model.bpk";
pub const REPORT_FILE: &str = "training.json";
const FORMAT_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Architecture {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub units: usize,
    pub layers: usize,
    pub activation: Activation,
    pub output_activation: String,
    pub weight_layout: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    pub format_version: u32,
    /// The registry name of the problem the network controls; its states, goal and controls
    /// are `architecture.inputs` and `outputs`.
    #[serde(default = "default_problem")]
    pub problem: String,
    pub architecture: Architecture,
    pub preprocessing: Preprocessing,
    pub test: TestMetrics,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingReport {
    pub spec: MlpSpec,
    /// The problem's columns the network learnt; `None` in reports written before problems
    /// were data (the quadcopter's).
    #[serde(default)]
    pub columns: Option<Columns>,
    pub settings: TrainSettings,
    pub dataset: DatasetSummary,
    /// The scalers fitted on the training subset: their target ranges set what a
    /// normalised MAE means in newtons and radians per second.
    pub preprocessing: Preprocessing,
    pub initial_learning_rate: f64,
    pub lr_finder: Option<LrFinding>,
    pub history: Vec<EpochMetrics>,
    pub best_epoch: usize,
    pub stop_reason: StopReason,
    /// Every try of the cell, the kept one marked (empty in reports written before tries).
    #[serde(default)]
    pub tries: Vec<TrainingTry>,
    pub test: TestMetrics,
}

impl ModelCard {
    pub fn new(
        spec: &MlpSpec,
        columns: &Columns,
        preprocessing: Preprocessing,
        test: TestMetrics,
    ) -> Self {
        Self {
            format_version: FORMAT_VERSION,
            problem: columns.problem.clone(),
            architecture: Architecture {
                inputs: columns.inputs(),
                outputs: columns.outputs(),
                units: spec.units,
                layers: spec.layers,
                activation: spec.activation,
                output_activation: "tanh".into(),
                weight_layout: "[out, in], y = x @ weight.T + bias (torch.nn.Linear)".into(),
            },
            preprocessing,
            test,
        }
    }

    pub fn spec(&self) -> MlpSpec {
        MlpSpec {
            units: self.architecture.units,
            layers: self.architecture.layers,
            activation: self.architecture.activation,
        }
    }

    /// The card's problem's columns, checked against the card's inputs, outputs and scalers:
    /// a network is only flown on the problem whose columns it learnt.
    pub fn columns(&self, path: &Path) -> Result<Columns> {
        let columns = Columns::for_problem(&self.problem)
            .map_err(|e| Error::model(path, format!("problem: {e}")))?;
        for (field, card, problem) in [
            (
                "architecture.inputs",
                &self.architecture.inputs,
                columns.inputs(),
            ),
            (
                "architecture.outputs",
                &self.architecture.outputs,
                columns.outputs(),
            ),
        ] {
            if *card != problem {
                return Err(Error::model(
                    path,
                    format!(
                        "{field} {card:?} are not problem {:?}'s {problem:?}",
                        self.problem
                    ),
                ));
            }
        }
        if !self.preprocessing.takes(columns.shape()) {
            return Err(Error::model(
                path,
                format!(
                    "preprocessing: scalers for {:?} do not fit problem {:?}'s {:?}",
                    self.preprocessing.shape(),
                    self.problem,
                    columns.shape()
                ),
            ));
        }
        Ok(columns)
    }
}

/// The card in `dir`, its columns checked against its problem ([`ModelCard::columns`]).
pub fn load_card(dir: &Path) -> Result<ModelCard> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let card: ModelCard = serde_json::from_slice(&text).map_err(|e| Error::model(&path, e))?;
    if card.format_version != FORMAT_VERSION {
        return Err(Error::model(
            &path,
            format!(
                "format_version {} is not the supported {FORMAT_VERSION}",
                card.format_version
            ),
        ));
    }
    card.columns(&path)?;
    Ok(card)
}

/// The layers of `model.safetensors` in `dir`, checked against its card.
pub fn load_layers(dir: &Path, card: &ModelCard) -> Result<Vec<DenseLayer>> {
    let path = dir.join(SAFETENSORS_FILE);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| Error::model(&path, e))?;
    let spec = card.spec();
    let shape = card.preprocessing.shape();
    let names = layer_names(spec.layers);
    let expected: Vec<String> = names
        .iter()
        .flat_map(|n| [format!("{n}.weight"), format!("{n}.bias")])
        .collect();
    if let Some(extra) = tensors
        .names()
        .into_iter()
        .find(|n| !expected.iter().any(|e| e == n))
    {
        return Err(Error::model(
            &path,
            format!("unexpected tensor `{extra}` for a {spec} network"),
        ));
    }
    let widths = spec.widths(shape);
    let mut layers = Vec::with_capacity(names.len());
    for (name, w) in names.iter().zip(widths.windows(2)) {
        let (inputs, outputs) = (w[0], w[1]);
        let weight = read_f32(
            &tensors,
            &path,
            &format!("{name}.weight"),
            &[outputs, inputs],
        )?;
        let bias = read_f32(&tensors, &path, &format!("{name}.bias"), &[outputs])?;
        layers.push(DenseLayer {
            inputs,
            outputs,
            weight: transpose(&weight, outputs, inputs),
            bias,
        });
    }
    Ok(layers)
}

impl NetworkLaw {
    /// The f64 law of the model in `dir` (`model.safetensors` + `model.json`), with the
    /// problem it was trained on.
    pub fn load(dir: &Path) -> Result<(Self, Columns)> {
        let card = load_card(dir)?;
        let columns = card.columns(&dir.join(CARD_FILE))?;
        let layers = load_layers(dir, &card)?;
        let law = Self::new(&layers, card.architecture.activation, card.preprocessing)?;
        Ok((law, columns))
    }

    /// [`NetworkLaw::load`], refused unless the model is `problem`'s.
    pub fn load_for(dir: &Path, problem: &str) -> Result<Self> {
        let (law, columns) = Self::load(dir)?;
        if columns.problem != problem {
            return Err(Error::model(
                dir.join(CARD_FILE),
                format!(
                    "problem: the model is {:?}'s, not {problem:?}'s",
                    columns.problem
                ),
            ));
        }
        Ok(law)
    }
}

fn layer_names(hidden: usize) -> Vec<String> {
    let mut names: Vec<String> = (0..hidden).map(|i| format!("hidden.{i}")).collect();
    names.push("output".into());
    names
}

/// `layers` (input first, `y = x W + b`) as `model.safetensors` bytes.
pub fn safetensors_bytes(layers: &[DenseLayer], path: &Path) -> Result<Vec<u8>> {
    let names = layer_names(layers.len() - 1);
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, l) in names.iter().zip(layers) {
        let weight = transpose(&l.weight, l.inputs, l.outputs);
        owned.push((
            format!("{name}.weight"),
            vec![l.outputs, l.inputs],
            le_bytes(&weight),
        ));
        owned.push((format!("{name}.bias"), vec![l.outputs], le_bytes(&l.bias)));
    }
    let mut views = Vec::with_capacity(owned.len());
    for (name, shape, data) in &owned {
        let view =
            TensorView::new(Dtype::F32, shape.clone(), data).map_err(|e| Error::model(path, e))?;
        views.push((name.clone(), view));
    }
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::serialize(views, Some(metadata)).map_err(|e| Error::model(path, e))
}

fn read_f32(
    tensors: &SafeTensors<'_>,
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>> {
    let view = tensors
        .tensor(name)
        .map_err(|e| Error::model(path, format!("tensor `{name}`: {e}")))?;
    if view.dtype() != Dtype::F32 || view.shape() != shape {
        return Err(Error::model(
            path,
            format!(
                "tensor `{name}` is {:?} {:?}, expected F32 {shape:?}",
                view.dtype(),
                view.shape()
            ),
        ));
    }
    Ok(view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn le_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Row-major `rows × cols` → row-major `cols × rows`.
fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; values.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = values[r * cols + c];
        }
    }
    out
}
