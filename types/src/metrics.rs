//! Test-set errors as in the paper's Table 5.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestMetrics {
    pub pairs: usize,
    /// Table 5 "normalised": MAE after preprocessing, averaged over the controls.
    pub mae_normalised: f64,
    /// MAE after preprocessing, per control.
    pub mae_scaled: Vec<f64>,
    /// Table 5 u1, u2 (the quadcopter's thrust in N and pitch rate in rad/s): MAE in
    /// physical units, per control.
    pub mae_physical: Vec<f64>,
    /// `mae_normalised` of the best constant predictor (the training-set median of each
    /// control), the floor any learned policy must clear.
    pub constant_mae_normalised: f64,
}
