//! Test-set errors as in the paper's Table 5.

use crate::dataset::Subset;
use crate::mlp::Mlp;
use crate::preprocessing::{Pairs, PreparedDataset};
pub use fleet_types::metrics::TestMetrics;

pub fn test_metrics(model: &Mlp, data: &PreparedDataset) -> TestMetrics {
    let test = data.pairs(Subset::Test);
    let p = data.preprocessing();
    let (inputs, targets) = test.gather(test.rows);
    let predictions = model.predict(&inputs);
    let outputs = test.shape.outputs;
    let mut scaled = vec![0.0; outputs];
    let mut physical = vec![0.0; outputs];
    for (i, (y_hat, y)) in predictions.iter().zip(&targets).enumerate() {
        let c = i % outputs;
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
        .map(|(i, y)| (f64::from(*y) - medians[i % outputs]).abs())
        .sum::<f64>()
        / (n * outputs as f64);

    TestMetrics {
        pairs: test.len(),
        mae_normalised: scaled.iter().sum::<f64>() / outputs as f64,
        mae_scaled: scaled,
        mae_physical: physical,
        constant_mae_normalised: constant,
    }
}

/// Mean squared error (the training loss) of `model` on the rows of `pairs` (each with its
/// trajectory's goal), computed in chunks.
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
    sum / (pairs.rows.len() * pairs.shape.outputs) as f64
}

fn medians(pairs: &Pairs<'_>) -> Vec<f64> {
    let outputs = pairs.shape.outputs;
    let mut out = vec![0.0; outputs];
    for (c, median) in out.iter_mut().enumerate() {
        let mut column: Vec<f32> = pairs
            .rows
            .iter()
            .map(|r| pairs.targets[*r as usize * outputs + c])
            .collect();
        let mid = column.len() / 2;
        let (_, m, _) = column.select_nth_unstable_by(mid, f32::total_cmp);
        *median = f64::from(*m);
    }
    out
}
