//! A trained policy on disk as the worker reads it (the format is docs/CONTRACTS.md's, written
//! by the trainer):
//!
//! - `model.safetensors`: `hidden.{i}.weight` `[units, inputs]`, `hidden.{i}.bias`,
//!   `output.weight` `[2, units]`, `output.bias`, float32, in `torch.nn.Linear` layout
//!   (`y = x Wᵀ + b`), readable by numpy / PyTorch with no code of ours;
//! - `model.json`: the problem, architecture (input and output columns) and scalers
//!   ([`PolicyCard`]), enough to rebuild the policy; a card without `problem` (written before
//!   problems were data) is the quadcopter's. The trainer's card adds its test metrics
//!   (`fleet_types::model::ModelCard`).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::law::NetworkLaw;
use super::mlp::{Activation, DenseLayer, NetworkShape};
use super::preprocessing::Preprocessing;
use crate::WorkerError;
use crate::problem::{self, Goal};

pub const SAFETENSORS_FILE: &str = "model.safetensors";
pub const CARD_FILE: &str = "model.json";
/// The files a policy is flown from, in the order they are fetched.
pub const POLICY_FILES: [&str; 2] = [CARD_FILE, SAFETENSORS_FILE];
pub const FORMAT_VERSION: u32 = 1;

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

/// What of `model.json` flies the policy: its problem, architecture and scalers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyCard {
    pub format_version: u32,
    /// The registry name of the problem the network controls; its states, goal and controls
    /// are `architecture.inputs` and `outputs`.
    #[serde(default = "default_problem")]
    pub problem: String,
    pub architecture: Architecture,
    pub preprocessing: Preprocessing,
}

fn default_problem() -> String {
    problem::DEFAULT.to_owned()
}

impl PolicyCard {
    /// The raw input and output widths of the card's problem: its states, then its goal where
    /// goals are sampled; its controls.
    pub fn problem_shape(&self, path: &Path) -> Result<NetworkShape, WorkerError> {
        let problem = problem::by_name(&self.problem)
            .map_err(|e| WorkerError::model(path, format!("problem: {e}")))?;
        let goal = matches!(problem.spec().goal, Goal::Sampled { .. });
        Ok(NetworkShape {
            inputs: problem.nx() * if goal { 2 } else { 1 },
            outputs: problem.nu(),
        })
    }

    /// The card's format version, and its scalers against its problem's widths (the input
    /// and output names are checked where the dataset's columns are known,
    /// `fleet_types::model::ModelCard::columns`).
    pub fn check(&self, path: &Path) -> Result<(), WorkerError> {
        if self.format_version != FORMAT_VERSION {
            return Err(WorkerError::model(
                path,
                format!(
                    "format_version {} is not the supported {FORMAT_VERSION}",
                    self.format_version
                ),
            ));
        }
        let shape = self.problem_shape(path)?;
        if !self.preprocessing.takes(shape) {
            return Err(WorkerError::model(
                path,
                format!(
                    "preprocessing: scalers for {:?} do not fit problem {:?}'s {shape:?}",
                    self.preprocessing.shape(),
                    self.problem,
                ),
            ));
        }
        Ok(())
    }
}

/// The policy card in `dir`, checked ([`PolicyCard::check`]).
pub fn load_card(dir: &Path) -> Result<PolicyCard, WorkerError> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read(&path).map_err(|e| WorkerError::io(path.display().to_string(), e))?;
    let card: PolicyCard =
        serde_json::from_slice(&text).map_err(|e| WorkerError::model(&path, e))?;
    card.check(&path)?;
    Ok(card)
}

/// The layers of `model.safetensors` in `dir`, checked against its card.
pub fn load_layers(dir: &Path, card: &PolicyCard) -> Result<Vec<DenseLayer>, WorkerError> {
    let path = dir.join(SAFETENSORS_FILE);
    let bytes = std::fs::read(&path).map_err(|e| WorkerError::io(path.display().to_string(), e))?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| WorkerError::model(&path, e))?;
    let (units, hidden) = (card.architecture.units, card.architecture.layers);
    let names = layer_names(hidden);
    let expected: Vec<String> = names
        .iter()
        .flat_map(|n| [format!("{n}.weight"), format!("{n}.bias")])
        .collect();
    if let Some(extra) = tensors
        .names()
        .into_iter()
        .find(|n| !expected.iter().any(|e| e == n))
    {
        return Err(WorkerError::model(
            &path,
            format!(
                "unexpected tensor `{extra}` for a {units}-{hidden}-{} network",
                card.architecture.activation
            ),
        ));
    }
    let widths = card.preprocessing.shape().widths(units, hidden);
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
    /// The f64 law of the model in `dir` (`model.safetensors` + `model.json`), with its card.
    pub fn load(dir: &Path) -> Result<(Self, PolicyCard), WorkerError> {
        let card = load_card(dir)?;
        let layers = load_layers(dir, &card)?;
        let law = Self::new(
            &layers,
            card.architecture.activation,
            card.preprocessing.clone(),
        )?;
        Ok((law, card))
    }

    /// [`NetworkLaw::load`], refused unless the model is `problem`'s.
    pub fn load_for(dir: &Path, problem: &str) -> Result<Self, WorkerError> {
        let (law, card) = Self::load(dir)?;
        if card.problem != problem {
            return Err(WorkerError::model(
                dir.join(CARD_FILE),
                format!(
                    "problem: the model is {:?}'s, not {problem:?}'s",
                    card.problem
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
pub fn safetensors_bytes(layers: &[DenseLayer], path: &Path) -> Result<Vec<u8>, WorkerError> {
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
        let view = TensorView::new(Dtype::F32, shape.clone(), data)
            .map_err(|e| WorkerError::model(path, e))?;
        views.push((name.clone(), view));
    }
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::serialize(views, Some(metadata)).map_err(|e| WorkerError::model(path, e))
}

fn read_f32(
    tensors: &SafeTensors<'_>,
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, WorkerError> {
    let view = tensors
        .tensor(name)
        .map_err(|e| WorkerError::model(path, format!("tensor `{name}`: {e}")))?;
    if view.dtype() != Dtype::F32 || view.shape() != shape {
        return Err(WorkerError::model(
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

/// Lowercase hex SHA-256 of the file at `path`, read a block at a time: the digest a fleet
/// job states for each model file, and the worker checks.
pub fn file_sha256(path: &Path) -> std::io::Result<String> {
    use sha2::Digest;
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let mut hasher = sha2::Sha256::new();
    let mut block = vec![0u8; 1 << 16];
    loop {
        match file.read(&mut block)? {
            0 => break,
            n => hasher.update(&block[..n]),
        }
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}
