//! Test-set errors as in the paper's Table 5.

use serde::{Deserialize, Serialize};

use crate::dataset::{OUTPUTS, Subset};
use crate::mlp::Mlp;
use crate::preprocessing::{Pairs, PreparedDataset};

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

pub fn test_metrics(model: &Mlp, data: &PreparedDataset) -> TestMetrics {
    let test = data.pairs(Subset::Test);
    let p = data.preprocessing();
    let (inputs, targets) = test.gather(test.rows);
    let predictions = model.predict(&inputs);
    let mut scaled = [0.0; OUTPUTS];
    let mut physical = [0.0; OUTPUTS];
    for (i, (y_hat, y)) in predictions.iter().zip(&targets).enumerate() {
        let c = i % OUTPUTS;
        let (y_hat, y) = (f64::from(*y_hat), f64::from(*y));
        scaled[c] += (y_hat - y).abs();
        physical[c] += (p.unscale_target(c, y_hat) - p.unscale_target(c, y)).abs();
    }
    let n = test.len() as f64;
    scaled.iter_mut().for_each(|v| *v /= n);
    physical.iter_mut().for_each(|v| *v /= n);

    let medians = medians(&data.pairs(Subset::Train));
    let constant = targets
        .iter()
        .enumerate()
        .map(|(i, y)| (f64::from(*y) - medians[i % OUTPUTS]).abs())
        .sum::<f64>()
        / (n * OUTPUTS as f64);

    TestMetrics {
        pairs: test.len(),
        mae_normalised: scaled.iter().sum::<f64>() / OUTPUTS as f64,
        mae_scaled: scaled,
        mae_physical: physical,
        constant_mae_normalised: constant,
    }
}

/// Mean squared error (the training loss) of `model` on `pairs`, computed in chunks.
pub fn mse(model: &Mlp, pairs: &Pairs<'_>) -> f64 {
    const CHUNK_ROWS: usize = 16_384;
    let mut sum = 0.0;
    for rows in pairs.rows.chunks(CHUNK_ROWS) {
        let (inputs, targets) = pairs.gather(rows);
        let predictions = model.predict(&inputs);
        sum += predictions
            .iter()
            .zip(&targets)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>();
    }
    sum / (pairs.len() * OUTPUTS) as f64
}

fn medians(pairs: &Pairs<'_>) -> [f64; OUTPUTS] {
    let mut out = [0.0; OUTPUTS];
    for (c, median) in out.iter_mut().enumerate() {
        let mut column: Vec<f32> = pairs
            .rows
            .iter()
            .map(|r| pairs.targets[*r as usize * OUTPUTS + c])
            .collect();
        let mid = column.len() / 2;
        let (_, m, _) = column.select_nth_unstable_by(mid, f32::total_cmp);
        *median = f64::from(*m);
    }
    out
}
