//! What a sweep fixes for every cell it trains.

use serde::{Deserialize, Serialize};

use crate::dataset::SplitSpec;
use crate::evaluation::EvaluationSettings;
use crate::training::TrainSettings;

/// Everything a sweep fixes for each of its cells; travels as JSON in the job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellSettings {
    pub training: TrainSettings,
    pub split: SplitSpec,
    pub evaluation: EvaluationSettings,
}
