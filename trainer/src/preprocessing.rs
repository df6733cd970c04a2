//! A dataset prepared once for training, with scalers ([`Preprocessing`], which travel with
//! the model and so live in `fleet_types`) fitted on its training subset.
//!
//! Plainly, the pair buffers are scaled in place and a batch is a copy of its rows. With
//! GCImOpt's options ([`PairOptions`]) the inputs stay as they were read and each batch is
//! made as it is drawn: its goals relabelled ([`Relabelling`]: a node paired with a later
//! node's state) and its inputs mapped to the problem's features, then scaled. The 14.8 M
//! relabelled pairs of 20,000 trajectories are thus never held, only the nodes they come from.

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

use crate::dataset::{Dataset, Subset, TrajectoryRows, shuffle};
use crate::error::{Result, TrainerError};
use fleet_types::mlp::NetworkShape;
pub use fleet_types::preprocessing::Preprocessing;
use fleet_types::training::TrainSettings;

/// GCImOpt's two options for goal-conditioned training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PairOptions {
    /// Intermediate-goal relabelling of the training pairs.
    pub relabel: bool,
    /// The problem's input features.
    pub features: bool,
}

impl PairOptions {
    pub fn of(settings: &TrainSettings) -> Self {
        Self {
            relabel: settings.goal_relabelling,
            features: settings.input_features,
        }
    }

    fn plain(&self) -> bool {
        !self.relabel && !self.features
    }
}

/// Raw training inputs the input scalers are fitted on when batches are made as they are
/// drawn: a uniform sample, as the relabelled pairs are too many to pass over for moments
/// that only set a scale.
const SCALER_SAMPLE: usize = 1 << 18;
/// Seed of that sample: the scalers depend on the data alone, not on a cell's seed.
const SCALER_SEED: u64 = 0x5CA1E;

/// Every (node, later node) pair of the training trajectories, numbered: trajectory by
/// trajectory, and within one of N intervals (points 0..=N) by goal node j = 1..=N, then
/// by node k = 0..j. N(N+1)/2 pairs a trajectory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Relabelling {
    /// Buffer row of each trajectory's point 0.
    starts: Vec<usize>,
    /// Pairs before each trajectory's, and the total last.
    offsets: Vec<u64>,
}

impl Relabelling {
    pub fn of<'a>(trajectories: impl Iterator<Item = &'a TrajectoryRows>) -> Result<Self> {
        let mut starts = Vec::new();
        let mut offsets = vec![0u64];
        for t in trajectories.filter(|t| t.len > 1) {
            let n = (t.len - 1) as u64;
            starts.push(t.start);
            offsets.push(offsets[offsets.len() - 1] + n * (n + 1) / 2);
        }
        let total = offsets[offsets.len() - 1];
        if total == 0 || total > u64::from(u32::MAX) {
            return Err(TrainerError::Dataset(format!(
                "{total} relabelled pairs: need at least one and at most {} a training index can address",
                u32::MAX
            )));
        }
        Ok(Self { starts, offsets })
    }

    /// Number of pairs.
    pub fn len(&self) -> u64 {
        self.offsets[self.offsets.len() - 1]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Pair `index`'s buffer rows: the node whose state and control it takes, and the later
    /// node whose state is its goal.
    pub fn pair(&self, index: u64) -> (usize, usize) {
        let t = self.offsets.partition_point(|&o| o <= index) - 1;
        let o = index - self.offsets[t];
        // The goal node j holds pairs j(j−1)/2 .. j(j+1)/2 of its trajectory.
        let mut j = ((1.0 + (1.0 + 8.0 * o as f64).sqrt()) / 2.0) as u64;
        while j * (j - 1) / 2 > o {
            j -= 1;
        }
        while j * (j + 1) / 2 <= o {
            j += 1;
        }
        let k = o - j * (j - 1) / 2;
        (self.starts[t] + k as usize, self.starts[t] + j as usize)
    }
}

/// A dataset ready to train on: scalers fitted on its training subset and its batches made
/// as [`PairOptions`] say. Every grid cell of a sweep trains on it, so it is prepared once.
#[derive(Debug)]
pub struct PreparedDataset {
    dataset: Dataset,
    preprocessing: Preprocessing,
    options: PairOptions,
    relabelling: Option<Relabelling>,
    train: Vec<u32>,
    validation: Vec<u32>,
    test: Vec<u32>,
}

impl PreparedDataset {
    /// Plain pairs: each node with its trajectory's goal, inputs as they are.
    pub fn new(dataset: Dataset) -> Result<Self> {
        Self::with_options(dataset, PairOptions::default())
    }

    pub fn with_options(dataset: Dataset, options: PairOptions) -> Result<Self> {
        let train = dataset.rows(Subset::Train);
        let columns = dataset.columns().clone();
        let preprocessing =
            fleet_types::preprocessing::fit(dataset.inputs(), dataset.targets(), &train, &columns)?;
        let relabelling = if options.relabel {
            if !columns.goal_inputs {
                return Err(TrainerError::Dataset(format!(
                    "goal relabelling needs sampled goals; problem {:?} has a fixed target",
                    columns.problem
                )));
            }
            Some(Relabelling::of(
                dataset
                    .trajectories()
                    .iter()
                    .filter(|t| t.subset == Subset::Train),
            )?)
        } else {
            None
        };
        let mut data = Self {
            validation: dataset.rows(Subset::Validation),
            test: dataset.rows(Subset::Test),
            train,
            preprocessing,
            options,
            relabelling,
            dataset,
        };
        let (inputs, targets) = data.dataset.buffers_mut();
        if options.plain() {
            data.preprocessing.apply(inputs, targets);
            return Ok(data);
        }
        data.preprocessing.apply_targets(targets);
        let features = if options.features {
            Some(fleet_types::features::for_columns(&columns)?)
        } else {
            None
        };
        let sample = data.scaler_sample();
        data.preprocessing = fleet_types::preprocessing::refit_inputs(
            data.preprocessing,
            features,
            &sample,
            &columns,
        )?;
        Ok(data)
    }

    /// Raw inputs of a uniform sample of the training batches' pairs, row-major.
    fn scaler_sample(&self) -> Vec<f64> {
        let train = self.pairs(Subset::Train);
        let mut rng = ChaCha8Rng::seed_from_u64(SCALER_SEED);
        let indices = train.sample(&mut rng, SCALER_SAMPLE);
        let mut raw = Vec::with_capacity(indices.len() * train.raw_width());
        let mut row = vec![0.0; train.raw_width()];
        for &i in &indices {
            train.raw_input(i, &mut row);
            raw.extend_from_slice(&row);
        }
        raw
    }

    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    pub fn preprocessing(&self) -> &Preprocessing {
        &self.preprocessing
    }

    pub fn options(&self) -> PairOptions {
        self.options
    }

    /// Scaled pairs of a subset; only the training subset is relabelled.
    pub fn pairs(&self, subset: Subset) -> Pairs<'_> {
        let inputs = self.dataset.inputs();
        let targets = self.dataset.targets();
        let rows = match subset {
            Subset::Train => &self.train,
            Subset::Validation => &self.validation,
            Subset::Test => &self.test,
        };
        if self.options.plain() {
            return Pairs::scaled(inputs, targets, self.dataset.columns().shape(), rows);
        }
        let relabelling = match subset {
            Subset::Train => self.relabelling.as_ref(),
            _ => None,
        };
        Pairs {
            inputs,
            targets,
            shape: self.preprocessing.shape(),
            rows,
            source: Source::Raw {
                preprocessing: &self.preprocessing,
                width: self.dataset.columns().shape().inputs,
                relabelling,
            },
        }
    }
}

/// Selected rows of row-major pair buffers: what the training loop consumes.
#[derive(Clone, Copy, Debug)]
pub struct Pairs<'a> {
    pub inputs: &'a [f32],
    pub targets: &'a [f32],
    /// Values per row of the network's input and of `targets`.
    pub shape: NetworkShape,
    /// The subset's buffer rows (each node with its trajectory's goal).
    pub rows: &'a [u32],
    source: Source<'a>,
}

/// What a row of `inputs` holds.
#[derive(Clone, Copy, Debug)]
enum Source<'a> {
    /// The network's scaled input.
    Scaled,
    /// The raw input, `width` values (the state, then the trajectory's goal), to be mapped
    /// and scaled by `preprocessing`; the batches are relabelled pairs where `relabelling`
    /// is given, rows otherwise.
    Raw {
        preprocessing: &'a Preprocessing,
        width: usize,
        relabelling: Option<&'a Relabelling>,
    },
}

impl<'a> Pairs<'a> {
    /// Pairs whose `inputs` already are the network's scaled inputs.
    pub fn scaled(
        inputs: &'a [f32],
        targets: &'a [f32],
        shape: NetworkShape,
        rows: &'a [u32],
    ) -> Self {
        Self {
            inputs,
            targets,
            shape,
            rows,
            source: Source::Scaled,
        }
    }

    /// Pairs a training epoch passes over: the relabelled pairs, or the rows.
    pub fn len(&self) -> usize {
        match self.source {
            Source::Raw {
                relabelling: Some(r),
                ..
            } => r.len() as usize,
            _ => self.rows.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn relabelling(&self) -> Option<&'a Relabelling> {
        match self.source {
            Source::Raw { relabelling, .. } => relabelling,
            Source::Scaled => None,
        }
    }

    /// Length of a raw input row.
    fn raw_width(&self) -> usize {
        match self.source {
            Source::Raw { width, .. } => width,
            Source::Scaled => self.shape.inputs,
        }
    }

    /// The batches of one epoch, `batch_size` batch indices each ([`Pairs::gather_batch`]):
    /// the rows shuffled (in `order`, reused between epochs), or, for relabelled pairs,
    /// as many batches drawn uniformly from all pairs, so that no epoch's order is held.
    pub fn epoch<'s>(
        &'s self,
        order: &'s mut Vec<u32>,
        rng: &'s mut ChaCha8Rng,
        batch_size: usize,
    ) -> Box<dyn ExactSizeIterator<Item = Vec<u32>> + 's> {
        if self.relabelling().is_some() {
            let batches = self.len().div_ceil(batch_size);
            return Box::new((0..batches).map(move |_| self.sample(rng, batch_size)));
        }
        if order.len() != self.rows.len() {
            *order = self.rows.to_vec();
        }
        shuffle(order, rng);
        Box::new(order.chunks(batch_size).map(<[u32]>::to_vec))
    }

    /// `n` batch indices drawn uniformly, with replacement, from an epoch's.
    fn sample(&self, rng: &mut ChaCha8Rng, n: usize) -> Vec<u32> {
        let len = self.len() as u64;
        (0..n)
            .map(|_| {
                // Multiply-shift: uniform below `len` with a bias under len / 2^64.
                let i = ((u128::from(rng.next_u64()) * u128::from(len)) >> 64) as u64;
                match self.relabelling() {
                    Some(_) => i as u32,
                    None => self.rows[i as usize],
                }
            })
            .collect()
    }

    /// The raw input and target row of batch index `index`: a relabelled pair, or a row.
    fn raw_input(&self, index: u32, out: &mut [f64]) -> usize {
        let width = self.raw_width();
        let (row, goal) = match self.relabelling() {
            Some(r) => {
                let (row, goal) = r.pair(u64::from(index));
                (row, Some(goal))
            }
            None => (index as usize, None),
        };
        for (o, v) in out
            .iter_mut()
            .zip(&self.inputs[row * width..(row + 1) * width])
        {
            *o = f64::from(*v);
        }
        if let Some(goal) = goal {
            // The goal is the later node's state: the first half of its row.
            let nx = width / 2;
            let state = &self.inputs[goal * width..goal * width + nx];
            for (o, v) in out[nx..].iter_mut().zip(state) {
                *o = f64::from(*v);
            }
        }
        row
    }

    /// Copies `rows` (buffer rows, each with its trajectory's goal) into contiguous
    /// row-major network inputs and targets.
    pub(crate) fn gather(&self, rows: &[u32]) -> (Vec<f32>, Vec<f32>) {
        self.collect(rows, false)
    }

    /// [`Pairs::gather`] of the indices of [`Pairs::epoch`]'s batches: relabelled pairs
    /// where the pairs are relabelled.
    pub(crate) fn gather_batch(&self, indices: &[u32]) -> (Vec<f32>, Vec<f32>) {
        self.collect(indices, self.relabelling().is_some())
    }

    fn collect(&self, indices: &[u32], relabelled: bool) -> (Vec<f32>, Vec<f32>) {
        let NetworkShape {
            inputs: n,
            outputs: m,
        } = self.shape;
        let mut inputs = Vec::with_capacity(indices.len() * n);
        let mut targets = Vec::with_capacity(indices.len() * m);
        let preprocessing = match self.source {
            Source::Scaled => {
                for &r in indices {
                    let r = r as usize;
                    inputs.extend_from_slice(&self.inputs[r * n..(r + 1) * n]);
                    targets.extend_from_slice(&self.targets[r * m..(r + 1) * m]);
                }
                return (inputs, targets);
            }
            Source::Raw { preprocessing, .. } => preprocessing,
        };
        let plain = Pairs {
            source: Source::Raw {
                preprocessing,
                width: self.raw_width(),
                relabelling: None,
            },
            ..*self
        };
        let source = if relabelled { self } else { &plain };
        let mut raw = vec![0.0; self.raw_width()];
        let mut scaled = vec![0.0; n];
        for &i in indices {
            let row = source.raw_input(i, &mut raw);
            preprocessing.scale_inputs(&raw, &mut scaled);
            inputs.extend(scaled.iter().map(|v| *v as f32));
            targets.extend_from_slice(&self.targets[row * m..(row + 1) * m]);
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

    fn rows(lens: &[usize]) -> Vec<TrajectoryRows> {
        let mut start = 0;
        lens.iter()
            .enumerate()
            .map(|(id, &len)| {
                let t = TrajectoryRows {
                    id: id as i64,
                    start,
                    len,
                    subset: Subset::Train,
                };
                start += len;
                t
            })
            .collect()
    }

    /// Every (node, later node) pair of each trajectory exactly once: N(N+1)/2 of a
    /// trajectory of N intervals, none across trajectories, a lone point giving none.
    #[test]
    fn relabelling_numbers_each_later_goal_once() {
        let lens = [41, 1, 2, 5];
        let trajectories = rows(&lens);
        let r = Relabelling::of(trajectories.iter()).unwrap();
        assert_eq!(r.len(), 820 + 1 + 10);
        let mut seen = std::collections::HashSet::new();
        for i in 0..r.len() {
            let (node, goal) = r.pair(i);
            let t = trajectories
                .iter()
                .find(|t| (t.start..t.start + t.len).contains(&node))
                .unwrap();
            assert!(node < goal && goal < t.start + t.len, "{i}: {node} {goal}");
            assert!(seen.insert((node, goal)), "{i} repeats ({node}, {goal})");
        }
        // Pair 0 of the 41-point trajectory is (0, 1); its last is (39, 40).
        assert_eq!((r.pair(0), r.pair(819)), ((0, 1), (39, 40)));
        assert_eq!(r.pair(820), (42, 43));
        assert!(Relabelling::of(rows(&[1, 1]).iter()).is_err());
    }

    #[test]
    fn scalers_round_trip_and_hit_the_stated_ranges() {
        let (mut inputs, mut targets) = sample();
        let rows: Vec<u32> = (0..50).collect();
        let p = fleet_types::preprocessing::fit(&inputs, &targets, &rows, &quadcopter()).unwrap();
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
        let a = fleet_types::preprocessing::fit(&inputs, &targets, &first, &quadcopter()).unwrap();
        let b = fleet_types::preprocessing::fit(&inputs, &targets, &all, &quadcopter()).unwrap();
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
        let err = fleet_types::preprocessing::fit(&inputs, &targets, &rows, &quadcopter())
            .unwrap_err()
            .to_string();
        assert!(err.contains("`theta`"), "{err}");
    }
}
