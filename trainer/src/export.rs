//! A trained cell on disk:
//!
//! - `model.safetensors`: `hidden.{i}.weight` `[units, inputs]`, `hidden.{i}.bias`,
//!   `output.weight` `[2, units]`, `output.bias`, float32, in `torch.nn.Linear` layout
//!   (`y = x Wᵀ + b`), readable by numpy / PyTorch with no code of ours;
//! - `model.json`: architecture and scalers ([`ModelCard`]), enough to rebuild the policy;
//! - `model.bpk`: the same parameters as a burn record (burnpack);
//! - `training.json`: the run ([`TrainingReport`]): settings, range-test curve, epoch history,
//!   test metrics.
//!
//! Each file is written to a scratch file and renamed, so a reader never sees half a model.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::dataset::{CONTROL_COLUMNS, DatasetSummary, STATE_COLUMNS};
use crate::error::{Result, TrainerError};
use crate::lr_finder::LrFinding;
use crate::metrics::TestMetrics;
use crate::mlp::{Activation, DenseLayer, Mlp, MlpSpec};
use crate::policy::Policy;
use crate::preprocessing::Preprocessing;
use crate::training::{EpochMetrics, StopReason, TrainSettings, TrainedModel};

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
    pub architecture: Architecture,
    pub preprocessing: Preprocessing,
    pub test: TestMetrics,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingReport {
    pub spec: MlpSpec,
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
    pub test: TestMetrics,
}

#[derive(Clone, Debug)]
pub struct ExportedFiles {
    pub safetensors: PathBuf,
    pub card: PathBuf,
    pub record: PathBuf,
    pub report: PathBuf,
}

pub fn save(trained: &TrainedModel, dir: &Path) -> Result<ExportedFiles> {
    std::fs::create_dir_all(dir).map_err(|e| TrainerError::io(dir, e))?;
    let files = ExportedFiles {
        safetensors: dir.join(SAFETENSORS_FILE),
        card: dir.join(CARD_FILE),
        record: dir.join(RECORD_FILE),
        report: dir.join(REPORT_FILE),
    };

    let card = ModelCard {
        format_version: FORMAT_VERSION,
        architecture: Architecture {
            inputs: STATE_COLUMNS.map(String::from).to_vec(),
            outputs: CONTROL_COLUMNS.map(String::from).to_vec(),
            units: trained.spec.units,
            layers: trained.spec.layers,
            activation: trained.spec.activation,
            output_activation: "tanh".into(),
            weight_layout: "[out, in], y = x @ weight.T + bias (torch.nn.Linear)".into(),
        },
        preprocessing: trained.preprocessing.clone(),
        test: trained.test.clone(),
    };
    write_atomically(&files.card, &to_json(&files.card, &card)?)?;
    write_atomically(
        &files.safetensors,
        &safetensors_bytes(&trained.model, &files.safetensors)?,
    )?;

    // burnpack writes through its own scratch file and rename.
    trained
        .model
        .clone()
        .save_file(&files.record)
        .map_err(|e| TrainerError::export(&files.record, e))?;

    let report = TrainingReport {
        spec: trained.spec,
        settings: trained.settings.clone(),
        dataset: trained.dataset.clone(),
        preprocessing: trained.preprocessing.clone(),
        initial_learning_rate: trained.initial_learning_rate,
        lr_finder: trained.lr_finder.clone(),
        history: trained.history.clone(),
        best_epoch: trained.best_epoch,
        stop_reason: trained.stop_reason,
        test: trained.test.clone(),
    };
    write_atomically(&files.report, &to_json(&files.report, &report)?)?;
    Ok(files)
}

pub fn load_card(dir: &Path) -> Result<ModelCard> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read(&path).map_err(|e| TrainerError::io(&path, e))?;
    let card: ModelCard =
        serde_json::from_slice(&text).map_err(|e| TrainerError::export(&path, e))?;
    if card.format_version != FORMAT_VERSION {
        return Err(TrainerError::export(
            &path,
            format!(
                "format_version {} is not the supported {FORMAT_VERSION}",
                card.format_version
            ),
        ));
    }
    Ok(card)
}

/// Rebuilds the policy from `model.safetensors` + `model.json`, as a user without burn would.
pub fn load_safetensors(dir: &Path, device: &Device) -> Result<Policy> {
    let card = load_card(dir)?;
    let path = dir.join(SAFETENSORS_FILE);
    let bytes = std::fs::read(&path).map_err(|e| TrainerError::io(&path, e))?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| TrainerError::export(&path, e))?;
    let spec = spec_of(&card);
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
        return Err(TrainerError::export(
            &path,
            format!("unexpected tensor `{extra}` for a {spec} network"),
        ));
    }
    let widths = spec.widths();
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
    Ok(Policy {
        model: Mlp::from_layers(layers, spec.activation, device)?,
        preprocessing: card.preprocessing,
    })
}

/// Rebuilds the policy from the burn record `model.bpk` + `model.json`.
pub fn load_record(dir: &Path, device: &Device) -> Result<Policy> {
    let card = load_card(dir)?;
    let path = dir.join(RECORD_FILE);
    // The skeleton's values are overwritten by the record, path by path.
    let model = Mlp::init(&spec_of(&card), 0, device)?
        .try_load_file(&path)
        .map_err(|e| TrainerError::export(&path, e))?;
    Ok(Policy {
        model,
        preprocessing: card.preprocessing,
    })
}

fn spec_of(card: &ModelCard) -> MlpSpec {
    MlpSpec {
        units: card.architecture.units,
        layers: card.architecture.layers,
        activation: card.architecture.activation,
    }
}

fn layer_names(hidden: usize) -> Vec<String> {
    let mut names: Vec<String> = (0..hidden).map(|i| format!("hidden.{i}")).collect();
    names.push("output".into());
    names
}

fn safetensors_bytes(model: &Mlp, path: &Path) -> Result<Vec<u8>> {
    let layers = model.layers();
    let names = layer_names(layers.len() - 1);
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, l) in names.iter().zip(&layers) {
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
            .map_err(|e| TrainerError::export(path, e))?;
        views.push((name.clone(), view));
    }
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::serialize(views, Some(metadata)).map_err(|e| TrainerError::export(path, e))
}

fn read_f32(
    tensors: &SafeTensors<'_>,
    path: &Path,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>> {
    let view = tensors
        .tensor(name)
        .map_err(|e| TrainerError::export(path, format!("tensor `{name}`: {e}")))?;
    if view.dtype() != Dtype::F32 || view.shape() != shape {
        return Err(TrainerError::export(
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

fn to_json(path: &Path, value: &impl Serialize) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(value).map_err(|e| TrainerError::export(path, e))
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(".tmp");
    path.with_file_name(name)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_path(path);
    let write = || -> std::io::Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()
    };
    write().map_err(|e| TrainerError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainerError::io(path, e))
}
