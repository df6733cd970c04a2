//! A trained cell on disk, the format both sides read without burn:
//!
//! - `model.safetensors` and `model.json`: the policy, read (and the weights written) by
//!   [`worker::policy`], which flies it for warm starts; the card adds the test metrics here
//!   ([`ModelCard`]);
//! - `model.bpk`: the same parameters as a burn record (burnpack; the trainer's alone);
//! - `training.json`: the run ([`TrainingReport`]): settings, range-test curve, epoch history,
//!   test metrics.

use std::path::Path;

use serde::{Deserialize, Serialize};
pub use worker::policy::{
    Architecture, CARD_FILE, FORMAT_VERSION, PolicyCard, SAFETENSORS_FILE, safetensors_bytes,
};

use crate::dataset::{Columns, DatasetSummary};
use crate::error::{Error, Result};
use crate::lr_finder::LrFinding;
use crate::metrics::TestMetrics;
use crate::mlp::{DenseLayer, MlpSpec};
use crate::preprocessing::Preprocessing;
use crate::training::{EpochMetrics, StopReason, TrainSettings, TrainingTry};

pub const RECORD_FILE: &str = "model.bpk";
pub const REPORT_FILE: &str = "training.json";

/// `model.json`: the policy's card (problem, architecture, scalers: what the worker flies,
/// [`PolicyCard`]) and the network's test metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    #[serde(flatten)]
    pub policy: PolicyCard,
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
            policy: PolicyCard {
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
            },
            test,
        }
    }

    pub fn spec(&self) -> MlpSpec {
        let architecture = &self.policy.architecture;
        MlpSpec {
            units: architecture.units,
            layers: architecture.layers,
            activation: architecture.activation,
        }
    }

    /// The card's problem's columns, checked against the card's inputs, outputs and scalers:
    /// a network is only flown on the problem whose columns it learnt.
    pub fn columns(&self, path: &Path) -> Result<Columns> {
        let policy = &self.policy;
        let columns = Columns::for_problem(&policy.problem)
            .map_err(|e| Error::model(path, format!("problem: {e}")))?;
        for (field, card, problem) in [
            (
                "architecture.inputs",
                &policy.architecture.inputs,
                columns.inputs(),
            ),
            (
                "architecture.outputs",
                &policy.architecture.outputs,
                columns.outputs(),
            ),
        ] {
            if *card != problem {
                return Err(Error::model(
                    path,
                    format!(
                        "{field} {card:?} are not problem {:?}'s {problem:?}",
                        policy.problem
                    ),
                ));
            }
        }
        Ok(columns)
    }
}

/// The card in `dir`, its policy checked ([`PolicyCard::check`]) and its columns against its
/// problem ([`ModelCard::columns`]).
pub fn load_card(dir: &Path) -> Result<ModelCard> {
    let path = dir.join(CARD_FILE);
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let card: ModelCard = serde_json::from_slice(&text).map_err(|e| Error::model(&path, e))?;
    // The columns first: a card of another problem is best told by its names.
    card.columns(&path)?;
    card.policy.check(&path)?;
    Ok(card)
}

/// The layers of `model.safetensors` in `dir`, checked against its card.
pub fn load_layers(dir: &Path, card: &ModelCard) -> Result<Vec<DenseLayer>> {
    Ok(worker::policy::load_layers(dir, &card.policy)?)
}
