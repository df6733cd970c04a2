//! Test-set errors as in the paper's Table 5.

use serde::{Deserialize, Serialize};

use crate::dataset::OUTPUTS;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestMetrics {
    pub pairs: usize,
    /// Table 5 "normalised": MAE after preprocessing, averaged over both controls.
    pub mae_normalised: f64,
    /// MAE after preprocessing, per control.
    pub mae_scaled: [f64; OUTPUTS],
    /// Table 5 u1, u2: MAE in physical units, thrust (N) and pitch rate (rad/s).
    pub mae_physical: [f64; OUTPUTS],
    /// `mae_normalised` of the best constant predictor (the training-set median of each
    /// control), the floor any learned policy must clear.
    pub constant_mae_normalised: f64,
}
