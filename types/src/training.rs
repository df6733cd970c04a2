//! How a cell trains (the paper's section "Deep neural network training", with Keras'
//! defaults where the paper relies on them) and what each epoch reports.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::lr_finder::LrFinderSettings;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearningRate {
    /// Run the range test first and start from its suggestion.
    Find(LrFinderSettings),
    Fixed(f64),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    pub batch_size: usize,
    pub max_epochs: usize,
    pub early_stopping_patience: usize,
    pub plateau_patience: usize,
    pub plateau_factor: f64,
    /// Absolute decrease of the validation loss (on scaled targets) below which an epoch
    /// does not count as progress for the plateau schedule. 0 by default; the `paper` preset
    /// sets Keras' `ReduceLROnPlateau` default of 1e-4, which the paper trained with and which
    /// on this loss scale halves the rate every third epoch from about the sixth
    /// (docs/ARCHITECTURE.md).
    #[serde(default)]
    pub plateau_min_delta: f64,
    /// The same for early stopping: Keras' `EarlyStopping` default is 0.
    #[serde(default)]
    pub early_stopping_min_delta: f64,
    pub learning_rate: LearningRate,
    /// Adam's ε; Keras' default, since the paper trained with Keras.
    pub adam_epsilon: f32,
    /// The sweep's seed; each cell draws its own from it and its network (`trainer::training::cell_seed`).
    pub seed: u64,
    /// Tries after the first when a try diverges ([`StopReason::Diverged`]), each from the
    /// same initial weights at a tenth of the previous try's initial rate.
    #[serde(default = "default_divergence_retries")]
    pub divergence_retries: usize,
    /// GCImOpt's intermediate-goal relabelling: each training node is paired with every later
    /// node's state as its goal, N(N+1)/2 pairs for a trajectory of N intervals, drawn batch
    /// by batch; validation and test keep each trajectory's own goal. Needs sampled goals.
    #[serde(default)]
    pub goal_relabelling: bool,
    /// GCImOpt's input features, as the problem declares them
    /// ([`crate::features::FeatureMap`]); the model card records them.
    #[serde(default)]
    pub input_features: bool,
}

fn default_divergence_retries() -> usize {
    2
}

/// Most tries after the first: each is a whole training run at a tenfold smaller rate.
pub const MAX_DIVERGENCE_RETRIES: usize = 5;

impl Default for TrainSettings {
    fn default() -> Self {
        Self {
            batch_size: 512,
            max_epochs: 100,
            early_stopping_patience: 5,
            plateau_patience: 3,
            plateau_factor: 0.5,
            plateau_min_delta: 0.0,
            early_stopping_min_delta: 0.0,
            learning_rate: LearningRate::Find(LrFinderSettings::default()),
            adam_epsilon: 1e-7,
            seed: 0,
            divergence_retries: default_divergence_retries(),
            goal_relabelling: false,
            input_features: false,
        }
    }
}

impl TrainSettings {
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 {
            return Err(Error::setting("batch_size", "must be at least 1"));
        }
        if self.max_epochs == 0 {
            return Err(Error::setting("max_epochs", "must be at least 1"));
        }
        if self.early_stopping_patience == 0 || self.plateau_patience == 0 {
            return Err(Error::setting(
                "patience",
                "early-stopping and plateau patience must be at least 1 epoch",
            ));
        }
        if !(self.plateau_factor > 0.0 && self.plateau_factor < 1.0) {
            return Err(Error::setting(
                "plateau_factor",
                format!("{} is not strictly between 0 and 1", self.plateau_factor),
            ));
        }
        for (field, value) in [
            ("plateau_min_delta", self.plateau_min_delta),
            ("early_stopping_min_delta", self.early_stopping_min_delta),
        ] {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(Error::setting(
                    field,
                    format!("{value} is not a non-negative finite number"),
                ));
            }
        }
        if self.divergence_retries > MAX_DIVERGENCE_RETRIES {
            return Err(Error::setting(
                "divergence_retries",
                format!(
                    "{} is more than {MAX_DIVERGENCE_RETRIES}",
                    self.divergence_retries
                ),
            ));
        }
        if let LearningRate::Fixed(lr) = self.learning_rate
            && !(lr > 0.0 && lr.is_finite())
        {
            return Err(Error::setting(
                "learning_rate",
                format!("{lr} is not a positive finite number"),
            ));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// 1-based.
    pub epoch: usize,
    pub train_loss: f64,
    pub validation_loss: f64,
    pub learning_rate: f64,
    pub seconds: f64,
    pub improved: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    EarlyStopping,
    EpochCap,
    /// A loss became non-finite, or the validation loss stayed above the untrained
    /// network's (or far above the first epoch's) for the early-stopping patience; the best
    /// epoch before it is kept and, while retries are left, the cell trains again.
    Diverged,
}

/// One whole training run of a cell from its initial weights: a cell trains again at a
/// tenth of the rate when a try diverges, and keeps every try's record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingTry {
    /// The rate the try started from (the range test's choice, or a tenth of the previous).
    pub learning_rate: f64,
    pub epochs: usize,
    /// `None` when no epoch reached a finite validation loss.
    pub best_epoch: Option<usize>,
    pub best_validation_loss: Option<f64>,
    pub stop_reason: StopReason,
    /// Why it stopped, in words (the figures that decided it).
    pub why: String,
    /// The cell keeps this try's network.
    pub kept: bool,
}
