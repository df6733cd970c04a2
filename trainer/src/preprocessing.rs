//! A dataset scaled once for training, with scalers ([`Preprocessing`], which travel with
//! the model and so live in `fleet_types`) fitted on its training subset.

use crate::dataset::{Dataset, Subset};
use crate::error::Result;
use fleet_types::mlp::NetworkShape;
pub use fleet_types::preprocessing::Preprocessing;

/// A dataset whose pairs have been transformed in place by scalers fitted on its training
/// subset: the form every grid cell of a sweep trains on, so it is prepared once.
#[derive(Debug)]
pub struct PreparedDataset {
    dataset: Dataset,
    preprocessing: Preprocessing,
    train: Vec<u32>,
    validation: Vec<u32>,
    test: Vec<u32>,
}

impl PreparedDataset {
    pub fn new(mut dataset: Dataset) -> Result<Self> {
        let train = dataset.rows(Subset::Train);
        let preprocessing = Preprocessing::fit(
            dataset.inputs(),
            dataset.targets(),
            &train,
            dataset.columns(),
        )?;
        let (inputs, targets) = dataset.buffers_mut();
        preprocessing.apply(inputs, targets);
        Ok(Self {
            validation: dataset.rows(Subset::Validation),
            test: dataset.rows(Subset::Test),
            train,
            dataset,
            preprocessing,
        })
    }

    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    pub fn preprocessing(&self) -> &Preprocessing {
        &self.preprocessing
    }

    /// Scaled pairs of a subset.
    pub fn pairs(&self, subset: Subset) -> Pairs<'_> {
        Pairs {
            inputs: self.dataset.inputs(),
            targets: self.dataset.targets(),
            shape: self.dataset.columns().shape(),
            rows: match subset {
                Subset::Train => &self.train,
                Subset::Validation => &self.validation,
                Subset::Test => &self.test,
            },
        }
    }
}

/// Selected rows of row-major pair buffers: what the training loop consumes.
#[derive(Clone, Copy, Debug)]
pub struct Pairs<'a> {
    pub inputs: &'a [f32],
    pub targets: &'a [f32],
    /// Values per row of `inputs` and of `targets`.
    pub shape: NetworkShape,
    pub rows: &'a [u32],
}

impl Pairs<'_> {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Copies `rows` into contiguous row-major buffers (inputs, targets).
    pub(crate) fn gather(&self, rows: &[u32]) -> (Vec<f32>, Vec<f32>) {
        let NetworkShape {
            inputs: n,
            outputs: m,
        } = self.shape;
        let mut inputs = Vec::with_capacity(rows.len() * n);
        let mut targets = Vec::with_capacity(rows.len() * m);
        for &r in rows {
            let r = r as usize;
            inputs.extend_from_slice(&self.inputs[r * n..(r + 1) * n]);
            targets.extend_from_slice(&self.targets[r * m..(r + 1) * m]);
        }
        (inputs, targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fleet_types::dataset::Columns;

    /// The quadcopter's 5 states in, 2 controls out.
    const INPUTS: usize = 5;
    const OUTPUTS: usize = 2;

    fn quadcopter() -> Columns {
        Columns::for_problem("quadcopter").unwrap()
    }

    fn sample() -> (Vec<f32>, Vec<f32>) {
        let mut inputs = Vec::new();
        let mut targets = Vec::new();
        for i in 0..50 {
            let f = i as f32;
            inputs.extend([f, -2.0 * f + 3.0, (f * 0.3).sin(), f * f, 0.01 * f - 0.2]);
            targets.extend([4.0 + (f * 0.1).cos(), 30.0 * (f * 0.05).tanh() - 5.0]);
        }
        (inputs, targets)
    }

    #[test]
    fn scalers_round_trip_and_hit_the_stated_ranges() {
        let (mut inputs, mut targets) = sample();
        let rows: Vec<u32> = (0..50).collect();
        let p = Preprocessing::fit(&inputs, &targets, &rows, &quadcopter()).unwrap();
        let raw_targets = targets.clone();
        p.apply(&mut inputs, &mut targets);
        for c in 0..INPUTS {
            let col: Vec<f64> = inputs
                .iter()
                .skip(c)
                .step_by(INPUTS)
                .map(|v| f64::from(*v))
                .collect();
            let mean = col.iter().sum::<f64>() / 50.0;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 50.0;
            assert!(
                mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5,
                "input {c}: {mean} {var}"
            );
        }
        for c in 0..OUTPUTS {
            let col = targets.iter().skip(c).step_by(OUTPUTS);
            let (lo, hi) = col.fold((f32::MAX, f32::MIN), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
            assert!(
                (lo + 1.0).abs() < 1e-6 && (hi - 1.0).abs() < 1e-6,
                "target {c}: {lo} {hi}"
            );
        }
        for (i, (scaled, raw)) in targets.iter().zip(&raw_targets).enumerate() {
            let back = p.unscale_target(i % OUTPUTS, f64::from(*scaled));
            assert!((back - f64::from(*raw)).abs() < 1e-5 * f64::from(raw.abs()).max(1.0));
            let again = p.scale_target(i % OUTPUTS, p.unscale_target(i % OUTPUTS, 0.37));
            assert!((again - 0.37).abs() < 1e-12);
        }
    }

    #[test]
    fn statistics_come_from_the_given_rows_only() {
        let (inputs, targets) = sample();
        let first: Vec<u32> = (0..25).collect();
        let all: Vec<u32> = (0..50).collect();
        let a = Preprocessing::fit(&inputs, &targets, &first, &quadcopter()).unwrap();
        let b = Preprocessing::fit(&inputs, &targets, &all, &quadcopter()).unwrap();
        assert!((a.input_mean[0] - 12.0).abs() < 1e-12);
        assert!((b.input_mean[0] - 24.5).abs() < 1e-12);
    }

    #[test]
    fn constant_column_is_refused_by_name() {
        let (mut inputs, targets) = sample();
        for row in inputs.chunks_exact_mut(INPUTS) {
            row[4] = 0.5;
        }
        let rows: Vec<u32> = (0..50).collect();
        let err = Preprocessing::fit(&inputs, &targets, &rows, &quadcopter())
            .unwrap_err()
            .to_string();
        assert!(err.contains("`theta`"), "{err}");
    }
}
