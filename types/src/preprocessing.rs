//! Fitting the scalers that travel with a model on a dataset's columns; the scalers
//! themselves and how they apply are the worker's ([`worker::policy::Preprocessing`]), which
//! flies the law for its warm starts.

pub use worker::policy::Preprocessing;

use crate::dataset::Columns;
use crate::error::{Error, Result};
use crate::features::{self, FeatureMap};

/// Fits the scalers on `rows` of row-major `inputs` and `targets`, one value per column of
/// `columns`' inputs and outputs.
pub fn fit(
    inputs: &[f32],
    targets: &[f32],
    rows: &[u32],
    columns: &Columns,
) -> Result<Preprocessing> {
    if rows.is_empty() {
        return Err(Error::Dataset(
            "cannot fit scalers on an empty training set".into(),
        ));
    }
    let outputs = columns.outputs();
    let input_names = columns.inputs();
    let fixed: Vec<bool> = (0..input_names.len())
        .map(|c| columns.is_fixed_input(c))
        .collect();
    let (input_mean, input_std) = moments(inputs, rows, &input_names, &fixed)?;
    let (target_mean, target_std) = moments(targets, rows, &outputs, &vec![false; outputs.len()])?;
    let width = outputs.len();
    let mut target_min = vec![f64::INFINITY; width];
    let mut target_max = vec![f64::NEG_INFINITY; width];
    for &r in rows {
        for c in 0..width {
            let z = (f64::from(targets[r as usize * width + c]) - target_mean[c]) / target_std[c];
            target_min[c] = target_min[c].min(z);
            target_max[c] = target_max[c].max(z);
        }
    }
    Ok(Preprocessing {
        input_mean,
        input_std,
        target_mean,
        target_std,
        target_min,
        target_max,
        features: None,
    })
}

/// `scalers` with the input scalers refitted on `raw`, a sample of the raw training
/// inputs the network will see (row-major: the state, then the goal), through `features`
/// where given. Training batches that are made as they are drawn (relabelled goals,
/// features) are scaled by these.
pub fn refit_inputs(
    mut scalers: Preprocessing,
    features: Option<FeatureMap>,
    raw: &[f64],
    columns: &Columns,
) -> Result<Preprocessing> {
    let raw_width = columns.shape().inputs;
    let (names, fixed) = match &features {
        Some(f) => {
            f.validate()?;
            (f.names.clone(), features::fixed(f, columns))
        }
        None => (
            columns.inputs(),
            (0..raw_width).map(|c| columns.is_fixed_input(c)).collect(),
        ),
    };
    let width = names.len();
    let rows = raw.len() / raw_width;
    if rows == 0 {
        return Err(Error::Dataset(
            "cannot fit input scalers on an empty sample".into(),
        ));
    }
    let mut values = vec![0.0f32; rows * width];
    for (row, dest) in raw
        .chunks_exact(raw_width)
        .zip(values.chunks_exact_mut(width))
    {
        match &features {
            Some(f) => {
                let mut out = vec![0.0f64; width];
                f.apply(row, &mut out);
                dest.iter_mut().zip(&out).for_each(|(d, v)| *d = *v as f32);
            }
            None => dest.iter_mut().zip(row).for_each(|(d, v)| *d = *v as f32),
        }
    }
    let all: Vec<u32> = (0..rows as u32).collect();
    let (mean, std) = moments(&values, &all, &names, &fixed)?;
    scalers.input_mean = mean;
    scalers.input_std = std;
    scalers.features = features;
    Ok(scalers)
}

/// Mean and population standard deviation of each of the `names.len()` columns of row-major
/// `values` over `rows`. A constant column is refused, unless `fixed` says the problem makes
/// it so (a goal component of one value, the cart-pole's goal velocities): its standard
/// deviation is then 1, so it is centred to 0 and carries nothing, as it has nothing to say.
fn moments(
    values: &[f32],
    rows: &[u32],
    names: &[String],
    fixed: &[bool],
) -> Result<(Vec<f64>, Vec<f64>)> {
    let (n, width) = (rows.len() as f64, names.len());
    let mut mean = vec![0.0; width];
    for &r in rows {
        for (c, m) in mean.iter_mut().enumerate() {
            *m += f64::from(values[r as usize * width + c]);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    // Two passes: the buffer is in memory and this avoids the cancellation of sum-of-squares.
    let mut var = vec![0.0; width];
    for &r in rows {
        for (c, v) in var.iter_mut().enumerate() {
            let d = f64::from(values[r as usize * width + c]) - mean[c];
            *v += d * d;
        }
    }
    let mut std = vec![0.0; width];
    for c in 0..width {
        std[c] = (var[c] / n).sqrt();
        if std[c] == 0.0 && fixed[c] {
            std[c] = 1.0;
        } else if std[c] == 0.0 || !std[c].is_finite() {
            return Err(Error::Dataset(format!(
                "column `{}` is constant ({}) over the training set, so it cannot be standardised",
                names[c], mean[c]
            )));
        }
    }
    Ok((mean, std))
}
