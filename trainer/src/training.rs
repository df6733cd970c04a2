//! The paper's training procedure for one grid cell: Adam on squared error, minibatches of
//! 512 reshuffled every epoch, learning rate from the range test, halved after 3 epochs without
//! validation improvement, early stopping after 5, best-validation parameters kept.

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;

use crate::backprop::CpuStepper;
use crate::dataset::{Columns, DatasetSummary, Subset};
use crate::error::{Result, TrainerError};
use crate::metrics::{TestMetrics, mse, test_metrics};
use crate::mlp::{Activation, Mlp, MlpSpec};
use crate::preprocessing::{PairOptions, Pairs, PreparedDataset, Preprocessing};
use fleet_types::lr_finder::{LrFinderSettings, LrFinding, LrSweep};
pub use fleet_types::training::{
    EpochMetrics, LearningRate, StopReason, TrainSettings, TrainingTry,
};

/// ChaCha8 streams of one seed: independent draws for each random choice of a run.
const INIT_STREAM: u64 = 0;
const SHUFFLE_STREAM: u64 = 1;
const LR_FINDER_STREAM: u64 = 2;
/// Streams from here on pick the cells' seeds, clear of the three above.
const CELL_STREAMS: u64 = 1 << 8;

/// What a caller sees while a cell trains: per-epoch metrics for the coordinator, per-batch
/// progress for a terminal.
#[derive(Debug)]
pub enum TrainEvent<'a> {
    LrFinderStep {
        step: usize,
        steps: usize,
    },
    LrFound(&'a LrFinding),
    Batch {
        epoch: usize,
        batch: usize,
        batches: usize,
    },
    Epoch(&'a EpochMetrics),
    /// The last try diverged: the cell trains again from its initial weights at this rate.
    Retry {
        attempt: usize,
        learning_rate: f64,
    },
}

#[derive(Debug)]
pub struct TrainedModel {
    pub spec: MlpSpec,
    /// The problem's input and output columns the network learnt.
    pub columns: Columns,
    /// Best-validation parameters, on the plain (non-autodiff) device.
    pub model: Mlp,
    pub preprocessing: Preprocessing,
    pub settings: TrainSettings,
    pub dataset: DatasetSummary,
    pub lr_finder: Option<LrFinding>,
    pub initial_learning_rate: f64,
    pub history: Vec<EpochMetrics>,
    pub best_epoch: usize,
    pub stop_reason: StopReason,
    /// Every try, the kept one marked; one unless a try diverged.
    pub tries: Vec<TrainingTry>,
    pub test: TestMetrics,
}

/// Early stopping, the plateau schedule and the best-parameter checkpoint, which watch the
/// same validation loss, each as its Keras callback does (the paper trained with Keras):
/// `ReduceLROnPlateau` counts an epoch as progress only if it beats its own best by more than
/// the absolute `plateau_min_delta`, and only then moves that best; `EarlyStopping` keeps a
/// best of its own, moved by improvements beyond `early_stopping_min_delta`, and
/// `ModelCheckpoint(save_best_only)` one moved by any strict improvement. Cooldown 0 and no
/// floor on the rate, as Keras' defaults.
#[derive(Clone, Debug)]
pub struct Plateau {
    learning_rate: f64,
    reduce: Watch,
    stop: Watch,
    checkpoint_best: f64,
    reduce_patience: usize,
    stop_patience: usize,
    factor: f64,
}

/// One callback's view of the history: its best loss and the epochs since it last moved.
#[derive(Clone, Debug)]
struct Watch {
    best: f64,
    wait: usize,
    min_delta: f64,
}

impl Watch {
    fn new(min_delta: f64) -> Self {
        Self {
            best: f64::INFINITY,
            wait: 0,
            min_delta,
        }
    }

    /// True when `loss` counts as progress (NaN never does); resets or advances the wait.
    fn observe(&mut self, loss: f64) -> bool {
        if loss < self.best - self.min_delta {
            self.best = loss;
            self.wait = 0;
            true
        } else {
            self.wait += 1;
            false
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Verdict {
    /// A new best validation loss: these parameters are the ones kept.
    pub improved: bool,
    /// The rate for the next epoch.
    pub learning_rate: f64,
    pub stop: bool,
}

impl Plateau {
    pub fn new(learning_rate: f64, settings: &TrainSettings) -> Self {
        Self {
            learning_rate,
            reduce: Watch::new(settings.plateau_min_delta),
            stop: Watch::new(settings.early_stopping_min_delta),
            checkpoint_best: f64::INFINITY,
            reduce_patience: settings.plateau_patience,
            stop_patience: settings.early_stopping_patience,
            factor: settings.plateau_factor,
        }
    }

    pub fn observe(&mut self, validation_loss: f64) -> Verdict {
        let improved = validation_loss < self.checkpoint_best;
        if improved {
            self.checkpoint_best = validation_loss;
        }
        if !self.reduce.observe(validation_loss) && self.reduce.wait >= self.reduce_patience {
            self.learning_rate *= self.factor;
            self.reduce.wait = 0;
        }
        self.stop.observe(validation_loss);
        Verdict {
            improved,
            learning_rate: self.learning_rate,
            stop: self.stop.wait >= self.stop_patience,
        }
    }
}

/// The model being optimised with its Adam state: on the CPU (flex) by [`CpuStepper`], on
/// other devices by burn's autodiff and Adam.
pub struct Stepper {
    inner: Inner,
    /// The plain device, where [`Stepper::snapshot`] puts the model.
    device: Device,
}

enum Inner {
    Cpu(CpuStepper),
    Autodiff(AutodiffStepper),
}

struct AutodiffStepper {
    model: Option<Mlp>,
    optimizer: ModuleOptimizer,
    device: Device,
}

impl AutodiffStepper {
    /// One step, its loss left on the device so that an epoch synchronises once.
    fn step(&mut self, pairs: &Pairs<'_>, rows: &[u32], learning_rate: f64) -> Tensor<1> {
        let (inputs, targets) = pairs.gather_batch(rows);
        let n = rows.len();
        let shape = pairs.shape;
        let x = Tensor::<2>::from_data(TensorData::new(inputs, [n, shape.inputs]), &self.device);
        let y = Tensor::<2>::from_data(TensorData::new(targets, [n, shape.outputs]), &self.device);
        let model = self
            .model
            .take()
            .expect("the model is put back after every step");
        let loss = (model.forward(x) - y).square().mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        self.model = Some(self.optimizer.step(learning_rate, model, grads));
        loss.detach()
    }
}

impl Stepper {
    /// `device` is the plain device the cell trains on (`Device::flex()`, `Device::wgpu(..)`).
    pub fn new(model: &Mlp, adam_epsilon: f32, device: &Device) -> Result<Self> {
        let inner = if *device == Device::flex() {
            Inner::Cpu(CpuStepper::new(
                model.layers(),
                model.activation(),
                adam_epsilon,
            ))
        } else {
            let autodiff = device.clone().autodiff();
            Inner::Autodiff(AutodiffStepper {
                model: Some(Mlp::from_layers(
                    model.layers(),
                    model.activation(),
                    &autodiff,
                )?),
                optimizer: AdamConfig::new().with_epsilon(adam_epsilon).init(),
                device: autodiff,
            })
        };
        Ok(Self {
            inner,
            device: device.clone(),
        })
    }

    /// One Adam update on the batch `rows` of `pairs` ([`Pairs::epoch`]'s indices); returns
    /// the minibatch loss.
    pub fn step(&mut self, pairs: &Pairs<'_>, rows: &[u32], learning_rate: f64) -> f32 {
        match &mut self.inner {
            Inner::Cpu(cpu) => {
                let (inputs, targets) = pairs.gather_batch(rows);
                cpu.step(&inputs, &targets, learning_rate)
            }
            Inner::Autodiff(a) => a.step(pairs, rows, learning_rate).into_scalar::<f32>(),
        }
    }

    /// One pass over the minibatches `order` (of [`Pairs::epoch`]); returns the mean
    /// minibatch loss.
    pub fn epoch(
        &mut self,
        pairs: &Pairs<'_>,
        order: impl ExactSizeIterator<Item = Vec<u32>>,
        learning_rate: f64,
        mut on_batch: impl FnMut(usize, usize),
    ) -> f64 {
        let batches = order.len();
        if let Inner::Autodiff(a) = &mut self.inner {
            // The losses stay on the device until the end: reading each back would wait
            // for every step.
            let mut sum: Option<Tensor<1>> = None;
            for (i, rows) in order.enumerate() {
                let loss = a.step(pairs, &rows, learning_rate);
                sum = Some(match sum {
                    Some(s) => s + loss,
                    None => loss,
                });
                on_batch(i + 1, batches);
            }
            return sum.map_or(f64::NAN, |s| {
                f64::from(s.into_scalar::<f32>()) / batches as f64
            });
        }
        let mut sum = 0.0f64;
        for (i, rows) in order.enumerate() {
            sum += f64::from(self.step(pairs, &rows, learning_rate));
            on_batch(i + 1, batches);
        }
        sum / batches as f64
    }

    /// The model as it is now, for inference on the plain device.
    pub fn snapshot(&self) -> Result<Mlp> {
        match &self.inner {
            Inner::Cpu(cpu) => Mlp::from_layers(cpu.layers(), cpu.activation(), &self.device),
            Inner::Autodiff(a) => Ok(a
                .model
                .as_ref()
                .expect("the model is put back after every step")
                .valid()),
        }
    }
}

/// Trains one grid cell on a prepared dataset and evaluates it on the test subset.
///
/// `device` is the plain device (`Device::flex()`, `Device::wgpu(..)`); autodiff is layered on
/// it here. `on_event` sees the range test, every minibatch and every epoch. A try that
/// diverges is followed by another from the same initial weights at a tenth of its rate, up
/// to `settings.divergence_retries` times; the cell keeps the first try that did not diverge,
/// or else the one with the lowest validation loss.
pub fn train_cell(
    data: &PreparedDataset,
    spec: &MlpSpec,
    settings: &TrainSettings,
    device: &Device,
    mut on_event: impl FnMut(TrainEvent<'_>),
) -> Result<TrainedModel> {
    if data.options() != PairOptions::of(settings) {
        return Err(TrainerError::Dataset(format!(
            "the dataset was prepared with {:?}, the settings ask for {:?}",
            data.options(),
            PairOptions::of(settings)
        )));
    }
    let train = data.pairs(Subset::Train);
    let (seed, initial) = initial_network(spec, settings, &train, device)?;
    let (lr_finder, initial_learning_rate) =
        choose_rate(&initial, &train, settings, seed, device, &mut on_event)?;
    let watch = DivergenceWatch::new(
        mse(&initial, &data.pairs(Subset::Validation)),
        settings.early_stopping_patience,
    );
    let cell = CellRun {
        data,
        initial: &initial,
        settings,
        seed,
        device,
    };
    let mut tries: Vec<Try> = Vec::new();
    let mut learning_rate = initial_learning_rate;
    loop {
        let t = cell.fit(learning_rate, watch.clone(), &mut on_event)?;
        let diverged = t.stop_reason == StopReason::Diverged;
        tries.push(t);
        if !diverged || tries.len() > settings.divergence_retries {
            break;
        }
        learning_rate *= RETRY_RATE_FACTOR;
        on_event(TrainEvent::Retry {
            attempt: tries.len() + 1,
            learning_rate,
        });
    }
    let (records, kept) = keep_one(tries);
    let (best_epoch, model) = kept.best.ok_or_else(|| {
        TrainerError::Diverged(format!(
            "no epoch of {spec} reached a finite validation loss in {} tries from {initial_learning_rate:e}",
            records.len()
        ))
    })?;
    let test = test_metrics(&model, data);
    Ok(TrainedModel {
        spec: *spec,
        columns: data.dataset().columns().clone(),
        model,
        preprocessing: data.preprocessing().clone(),
        settings: settings.clone(),
        dataset: data.dataset().summary().clone(),
        lr_finder,
        initial_learning_rate,
        history: kept.history,
        best_epoch,
        stop_reason: kept.stop_reason,
        tries: records,
        test,
    })
}

/// A retry starts from this fraction of the diverged try's initial rate.
pub const RETRY_RATE_FACTOR: f64 = 0.1;

/// The range test's suggestion, or the fixed rate.
fn choose_rate(
    initial: &Mlp,
    train: &Pairs<'_>,
    settings: &TrainSettings,
    seed: u64,
    device: &Device,
    on_event: &mut impl FnMut(TrainEvent<'_>),
) -> Result<(Option<LrFinding>, f64)> {
    Ok(match &settings.learning_rate {
        LearningRate::Fixed(lr) => (None, *lr),
        LearningRate::Find(finder) => {
            let finding = sweep_rates(initial, train, finder, settings, seed, device, on_event)?;
            on_event(TrainEvent::LrFound(&finding));
            let lr = finding.suggested_lr;
            (Some(finding), lr)
        }
    })
}

/// One try: the epochs it ran, the best-validation parameters and why it stopped.
struct Try {
    learning_rate: f64,
    history: Vec<EpochMetrics>,
    best: Option<(usize, Mlp)>,
    stop_reason: StopReason,
    why: String,
}

impl Try {
    fn best_validation_loss(&self) -> Option<f64> {
        let (epoch, _) = self.best.as_ref()?;
        self.history
            .iter()
            .find(|m| m.epoch == *epoch)
            .map(|m| m.validation_loss)
    }

    fn record(&self, kept: bool) -> TrainingTry {
        TrainingTry {
            learning_rate: self.learning_rate,
            epochs: self.history.len(),
            best_epoch: self.best.as_ref().map(|(e, _)| *e),
            best_validation_loss: self.best_validation_loss(),
            stop_reason: self.stop_reason,
            why: self.why.clone(),
            kept,
        }
    }
}

/// Every try's record, and the try the cell keeps: the last when it did not diverge, else
/// the one whose best validation loss is lowest.
fn keep_one(mut tries: Vec<Try>) -> (Vec<TrainingTry>, Try) {
    let last = tries.len() - 1;
    let kept = if tries[last].stop_reason != StopReason::Diverged {
        last
    } else {
        (0..tries.len())
            .min_by(|&a, &b| {
                let loss = |i: usize| tries[i].best_validation_loss().unwrap_or(f64::INFINITY);
                loss(a).total_cmp(&loss(b))
            })
            .unwrap_or(last)
    };
    let records = tries
        .iter()
        .enumerate()
        .map(|(i, t)| t.record(i == kept))
        .collect();
    (records, tries.swap_remove(kept))
}

/// What every try of one cell shares.
struct CellRun<'a> {
    data: &'a PreparedDataset,
    initial: &'a Mlp,
    settings: &'a TrainSettings,
    seed: u64,
    device: &'a Device,
}

impl CellRun<'_> {
    /// One try from the initial weights at `learning_rate`: Adam epochs under the plateau
    /// schedule and early stopping, watched for divergence.
    fn fit(
        &self,
        learning_rate: f64,
        mut divergence: DivergenceWatch,
        on_event: &mut impl FnMut(TrainEvent<'_>),
    ) -> Result<Try> {
        let settings = self.settings;
        let (train, validation) = (
            self.data.pairs(Subset::Train),
            self.data.pairs(Subset::Validation),
        );
        let mut stepper = Stepper::new(self.initial, settings.adam_epsilon, self.device)?;
        let mut plateau = Plateau::new(learning_rate, settings);
        let mut rng = ChaCha8Rng::seed_from_u64(seed_stream(self.seed, SHUFFLE_STREAM));
        let mut order = Vec::new();
        let mut t = Try {
            learning_rate,
            history: Vec::new(),
            best: None,
            stop_reason: StopReason::EpochCap,
            why: format!("reached the cap of {} epochs", settings.max_epochs),
        };
        let mut rate = learning_rate;
        for epoch in 1..=settings.max_epochs {
            let started = Instant::now();
            let train_loss = stepper.epoch(
                &train,
                train.epoch(&mut order, &mut rng, settings.batch_size),
                rate,
                |batch, batches| {
                    on_event(TrainEvent::Batch {
                        epoch,
                        batch,
                        batches,
                    })
                },
            );
            if !train_loss.is_finite() {
                t.stop_reason = StopReason::Diverged;
                t.why = format!("training loss {train_loss} at epoch {epoch}");
                break;
            }
            let snapshot = stepper.snapshot()?;
            let validation_loss = mse(&snapshot, &validation);
            let verdict = plateau.observe(validation_loss);
            let metrics = EpochMetrics {
                epoch,
                train_loss,
                validation_loss,
                learning_rate: rate,
                seconds: started.elapsed().as_secs_f64(),
                improved: verdict.improved,
            };
            on_event(TrainEvent::Epoch(&metrics));
            t.history.push(metrics);
            if verdict.improved {
                t.best = Some((epoch, snapshot));
            }
            if let Some(why) = divergence.observe(epoch, validation_loss) {
                t.stop_reason = StopReason::Diverged;
                t.why = why;
                break;
            }
            if verdict.stop {
                t.stop_reason = StopReason::EarlyStopping;
                t.why = format!(
                    "{} epochs without progress on the validation loss",
                    settings.early_stopping_patience
                );
                break;
            }
            rate = verdict.learning_rate;
        }
        Ok(t)
    }
}

/// How many times the first epoch's validation loss a try may rise to before it counts as
/// diverged (with the patience below).
pub const DIVERGENCE_RISE: f64 = 10.0;

/// Decides that a try has diverged: its validation loss is not finite, or it has stayed
/// above a ceiling for `patience` epochs in a row. The ceiling is the lower of the untrained
/// network's validation loss (which predicts about the targets' mean: a network worse than
/// that has learnt nothing) and [`DIVERGENCE_RISE`] times the first epoch's (a network that
/// learnt and then blew up).
#[derive(Clone, Debug)]
pub struct DivergenceWatch {
    untrained: f64,
    first: Option<f64>,
    above: usize,
    patience: usize,
}

impl DivergenceWatch {
    pub fn new(untrained_validation_loss: f64, patience: usize) -> Self {
        Self {
            untrained: untrained_validation_loss,
            first: None,
            above: 0,
            patience,
        }
    }

    /// `Some(why)` once the try counts as diverged.
    pub fn observe(&mut self, epoch: usize, validation_loss: f64) -> Option<String> {
        if !validation_loss.is_finite() {
            return Some(format!(
                "validation loss {validation_loss} at epoch {epoch}"
            ));
        }
        let first = *self.first.get_or_insert(validation_loss);
        let ceiling = self.untrained.min(DIVERGENCE_RISE * first);
        if validation_loss > ceiling {
            self.above += 1;
        } else {
            self.above = 0;
        }
        (self.above >= self.patience).then(|| {
            format!(
                "validation loss {validation_loss:.3e} at epoch {epoch}, above {ceiling:.3e} for {} epochs (the untrained network's {:.3e}, {DIVERGENCE_RISE}× the first epoch's {first:.3e})",
                self.patience, self.untrained
            )
        })
    }
}

/// The learning-rate range test alone, from the same initial weights and with the same
/// seeds that [`train_cell`] would use for `spec`.
pub fn range_test(
    data: &PreparedDataset,
    spec: &MlpSpec,
    settings: &TrainSettings,
    finder: &LrFinderSettings,
    device: &Device,
    mut on_event: impl FnMut(TrainEvent<'_>),
) -> Result<LrFinding> {
    let train = data.pairs(Subset::Train);
    let (seed, initial) = initial_network(spec, settings, &train, device)?;
    sweep_rates(
        &initial,
        &train,
        finder,
        settings,
        seed,
        device,
        &mut on_event,
    )
}

/// The cell's seed and its initial weights, once the settings are checked.
fn initial_network(
    spec: &MlpSpec,
    settings: &TrainSettings,
    train: &Pairs<'_>,
    device: &Device,
) -> Result<(u64, Mlp)> {
    settings.validate()?;
    spec.validate()?;
    let seed = cell_seed(settings.seed, spec);
    let model = Mlp::init(spec, train.shape, seed_stream(seed, INIT_STREAM), device)?;
    Ok((seed, centre_output(model, train, device)?))
}

/// Training rows whose mean output [`centre_output`] matches to the targets' mean.
const CENTRING_ROWS: usize = 4096;

/// Shifts the output layer's bias so that, over the first training rows, the mean
/// pre-activation of each output is atanh of its targets' mean. With Glorot weights and zero
/// biases a softplus network's hidden units are all positive, so its outputs start offset by
/// O(1) before tanh; removing that offset is the first thing training does, at any rate,
/// and the range test would read that fall as the steepest descent.
fn centre_output(model: Mlp, train: &Pairs<'_>, device: &Device) -> Result<Mlp> {
    let rows = &train.rows[..train.rows.len().min(CENTRING_ROWS)];
    if rows.is_empty() {
        return Ok(model);
    }
    let (inputs, _) = train.gather(rows);
    let outputs = model.predict(&inputs);
    let atanh = |y: f64| y.clamp(-0.999_999, 0.999_999).atanh();
    let width = train.shape.outputs;
    let mut shift = vec![0.0f64; width];
    for (o, shift) in shift.iter_mut().enumerate() {
        let (mut pre, mut target) = (0.0f64, 0.0f64);
        for (k, &r) in rows.iter().enumerate() {
            pre += atanh(f64::from(outputs[k * width + o]));
            target += f64::from(train.targets[r as usize * width + o]);
        }
        let n = rows.len() as f64;
        *shift = atanh(target / n) - pre / n;
    }
    let activation = model.activation();
    let mut layers = model.layers();
    let output = layers.last_mut().expect("a network has an output layer");
    for (b, s) in output.bias.iter_mut().zip(shift) {
        *b += s as f32;
    }
    Mlp::from_layers(layers, activation, device)
}

fn sweep_rates(
    model: &Mlp,
    train: &Pairs<'_>,
    finder: &LrFinderSettings,
    settings: &TrainSettings,
    seed: u64,
    device: &Device,
    on_event: &mut impl FnMut(TrainEvent<'_>),
) -> Result<LrFinding> {
    let mut sweep = LrSweep::new(finder.clone())?;
    let mut stepper = Stepper::new(model, settings.adam_epsilon, device)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed_stream(seed, LR_FINDER_STREAM));
    let mut order = Vec::new();
    let mut step = 0;
    'sweep: loop {
        for rows in train.epoch(&mut order, &mut rng, settings.batch_size) {
            let loss = stepper.step(train, &rows, sweep.lr(step));
            step += 1;
            on_event(TrainEvent::LrFinderStep {
                step,
                steps: sweep.steps(),
            });
            if !sweep.record(f64::from(loss)) {
                break 'sweep;
            }
        }
    }
    Ok(sweep.finish()?)
}

/// The seed of one network of a sweep: the paper trains every network independently, so the
/// ReLU and softplus cells of one shape (and any two shapes) start from unrelated weights
/// and shuffles, while the same sweep seed reproduces each cell exactly.
pub fn cell_seed(seed: u64, spec: &MlpSpec) -> u64 {
    let activation = match spec.activation {
        Activation::Relu => 0,
        Activation::Softplus => 1,
    };
    let shape = ((spec.units as u64) << 16) ^ ((spec.layers as u64) << 2) ^ activation;
    seed_stream(seed, CELL_STREAMS + shape)
}

/// Distinct, reproducible seeds for the independent random choices of one run.
fn seed_stream(seed: u64, stream: u64) -> u64 {
    // SplitMix64 finaliser: neighbouring (seed, stream) pairs give unrelated seeds.
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::QUADCOPTER;

    const INPUTS: usize = QUADCOPTER.inputs;
    const OUTPUTS: usize = QUADCOPTER.outputs;

    /// `rows` inputs spread over ±1.5 and their targets, entry `i` of the flat target array
    /// being `target(i)`.
    fn synthetic(rows: usize, target: impl Fn(usize) -> f32) -> (Vec<f32>, Vec<f32>) {
        let inputs = (0..rows * INPUTS)
            .map(|i| (i as f32 * 0.731).sin() * 1.5)
            .collect();
        (inputs, (0..rows * OUTPUTS).map(target).collect())
    }

    #[test]
    fn centring_moves_only_the_output_bias_onto_the_targets_mean() {
        let rows = 5000;
        // Means 0.3 and −0.2, spread ±0.4.
        let (inputs, targets) = synthetic(rows, |i| {
            [0.3, -0.2][i % 2] + 0.4 * (i as f32 * 0.377).cos()
        });
        let order: Vec<u32> = (0..rows as u32).collect();
        let pairs = Pairs::scaled(&inputs, &targets, QUADCOPTER, &order);
        let flex = Device::flex();
        for activation in [Activation::Relu, Activation::Softplus] {
            let spec = MlpSpec {
                units: 32,
                layers: 3,
                activation,
            };
            let initial = Mlp::init(&spec, QUADCOPTER, 11, &flex).unwrap();
            let before = initial.layers();
            let centred = centre_output(initial, &pairs, &flex).unwrap();
            let after = centred.layers();
            let last = after.len() - 1;
            for (l, (a, b)) in after.iter().zip(&before).enumerate() {
                assert_eq!(a.weight, b.weight, "layer {l}: weights unchanged");
                if l < last {
                    assert_eq!(a.bias, b.bias, "layer {l}: hidden biases unchanged");
                }
            }
            let y = centred.predict(&inputs[..CENTRING_ROWS * INPUTS]);
            for (o, mean) in [0.3f64, -0.2].into_iter().enumerate() {
                let target: f64 = (0..CENTRING_ROWS)
                    .map(|k| f64::from(targets[k * OUTPUTS + o]))
                    .sum::<f64>()
                    / CENTRING_ROWS as f64;
                assert!((target - mean).abs() < 0.02, "fixture: {target}");
                let pre: f64 = (0..CENTRING_ROWS)
                    .map(|k| f64::from(y[k * OUTPUTS + o]).atanh())
                    .sum::<f64>()
                    / CENTRING_ROWS as f64;
                assert!(
                    (pre - target.atanh()).abs() < 1e-4,
                    "{activation} output {o}: mean pre-activation {pre} vs atanh {}",
                    target.atanh()
                );
            }
        }
    }

    /// The CPU step is burn's autodiff and Adam written out: the same updates, step by step.
    #[test]
    fn the_cpu_step_follows_burn_autodiff_and_adam() {
        let rows = 300;
        let (inputs, targets) = synthetic(rows, |i| (i as f32 * 0.377).cos() * 0.8);
        let order: Vec<u32> = (0..rows as u32).rev().collect();
        let pairs = Pairs::scaled(&inputs, &targets, QUADCOPTER, &order);
        for activation in [Activation::Relu, Activation::Softplus] {
            let spec = MlpSpec {
                units: 24,
                layers: 2,
                activation,
            };
            let flex = Device::flex();
            let initial = Mlp::init(&spec, QUADCOPTER, 3, &flex).unwrap();
            let mut cpu = Stepper::new(&initial, 1e-7, &flex).unwrap();
            assert!(matches!(cpu.inner, Inner::Cpu(_)));
            let autodiff = flex.clone().autodiff();
            let mut reference = AutodiffStepper {
                model: Some(Mlp::from_layers(initial.layers(), activation, &autodiff).unwrap()),
                optimizer: AdamConfig::new().with_epsilon(1e-7).init(),
                device: autodiff,
            };
            for step in 0..4 {
                let lr = 1e-3 * (step + 1) as f64;
                let a = cpu.step(&pairs, &order[..256], lr);
                let b = reference
                    .step(&pairs, &order[..256], lr)
                    .into_scalar::<f32>();
                assert!(
                    (a - b).abs() <= 1e-5 * b,
                    "{activation} step {step}: loss {a} vs {b}"
                );
            }
            let ours = cpu.snapshot().unwrap().layers();
            let theirs = reference.model.as_ref().unwrap().valid().layers();
            let before = initial.layers();
            for ((o, t), b) in ours.iter().zip(&theirs).zip(&before) {
                let values = |l: &crate::mlp::DenseLayer| {
                    l.weight
                        .iter()
                        .chain(&l.bias)
                        .copied()
                        .collect::<Vec<f32>>()
                };
                for ((o, t), b) in values(o).iter().zip(values(t)).zip(values(b)) {
                    // Four steps of up to 4e-3 each: the moves agree to a few per cent.
                    let (ours, theirs) = (o - b, t - b);
                    assert!(
                        (ours - theirs).abs() <= 1e-5 + 0.03 * theirs.abs(),
                        "{activation}: moved {ours} vs burn's {theirs}"
                    );
                }
            }
        }
    }

    /// The paper's schedule (halve after 3, stop after 5) with Keras' `min_delta`s.
    fn paper(plateau_min_delta: f64) -> TrainSettings {
        TrainSettings {
            plateau_min_delta,
            ..TrainSettings::default()
        }
    }

    fn run(losses: &[f64]) -> Vec<Verdict> {
        let mut p = Plateau::new(1e-3, &paper(0.0));
        losses.iter().map(|l| p.observe(*l)).collect()
    }

    #[test]
    fn improvements_below_keras_min_delta_halve_the_rate_but_keep_training() {
        // Validation loss falling by 3e-5 an epoch: each epoch is a new best, so nothing
        // stops, but only a fall of more than 1e-4 from the plateau's own best counts for
        // the rate, as in Keras' ReduceLROnPlateau(min_delta=1e-4).
        let losses = [
            0.0100, 0.00997, 0.00994, 0.00991, 0.00988, 0.00985, 0.00982, 0.00979,
        ];
        let mut p = Plateau::new(1e-3, &paper(1e-4));
        let v: Vec<Verdict> = losses.iter().map(|l| p.observe(*l)).collect();
        let lrs: Vec<f64> = v.iter().map(|v| v.learning_rate).collect();
        // 0.00991 is not below 0.0100 − 1e-4: the third epoch without progress halves the
        // rate; 0.00988 is, and becomes the plateau's best; 0.00979 is not below 0.00978.
        assert_eq!(lrs, [1e-3, 1e-3, 1e-3, 5e-4, 5e-4, 5e-4, 5e-4, 2.5e-4]);
        assert!(v.iter().all(|v| v.improved && !v.stop));
        // With min_delta 0 every one of these epochs is progress and the rate stays.
        let mut p = Plateau::new(1e-3, &paper(0.0));
        assert!(losses.iter().all(|l| p.observe(*l).learning_rate == 1e-3));
    }

    #[test]
    fn early_stopping_min_delta_is_absolute_too() {
        let settings = TrainSettings {
            early_stopping_min_delta: 1e-3,
            ..paper(0.0)
        };
        let mut p = Plateau::new(1e-3, &settings);
        // Falls of 1e-4 are kept as best parameters, but five of them do not add up to the
        // 1e-3 that would reset the stopping count.
        let v: Vec<Verdict> = (0..6).map(|i| p.observe(0.1 - 1e-4 * i as f64)).collect();
        assert!(v.iter().all(|v| v.improved));
        assert_eq!(
            v.iter().map(|v| v.stop).collect::<Vec<_>>(),
            [false, false, false, false, false, true]
        );
    }

    #[test]
    fn cells_of_one_sweep_get_distinct_seeds() {
        let mut seeds = std::collections::HashSet::new();
        for units in [50, 100, 200, 500, 1000] {
            for layers in 1..=10 {
                for activation in [Activation::Relu, Activation::Softplus] {
                    let spec = MlpSpec {
                        units,
                        layers,
                        activation,
                    };
                    assert!(seeds.insert(cell_seed(0, &spec)), "{spec} repeats a seed");
                }
            }
        }
        let spec = MlpSpec {
            units: 100,
            layers: 3,
            activation: Activation::Relu,
        };
        assert_eq!(cell_seed(0, &spec), cell_seed(0, &spec));
        assert_ne!(cell_seed(0, &spec), cell_seed(1, &spec));
        // Pinned: a change here changes every trained network of every sweep.
        assert_eq!(cell_seed(0, &spec), 0x92d9_ada8_4415_a6d5);
    }

    #[test]
    fn plateau_halves_after_three_flat_epochs_and_stops_after_five() {
        let v = run(&[1.0, 0.9, 0.95, 0.91, 0.92, 0.93, 0.94]);
        let lrs: Vec<f64> = v.iter().map(|v| v.learning_rate).collect();
        assert_eq!(lrs, [1e-3, 1e-3, 1e-3, 1e-3, 5e-4, 5e-4, 5e-4]);
        let stops: Vec<bool> = v.iter().map(|v| v.stop).collect();
        assert_eq!(stops, [false, false, false, false, false, false, true]);
        assert!(v[0].improved && v[1].improved && !v[2].improved);
    }

    #[test]
    fn improvement_resets_both_counters() {
        // Two flat epochs, an improvement, then three flat: one halving, no stop.
        let v = run(&[1.0, 1.0, 1.0, 0.5, 0.6, 0.6, 0.6, 0.4]);
        assert_eq!(v[6].learning_rate, 5e-4);
        assert_eq!(v[5].learning_rate, 1e-3);
        assert!(v.iter().all(|v| !v.stop));
        assert!(v[7].improved);
    }

    #[test]
    fn long_plateau_halves_repeatedly_until_stopped() {
        let settings = TrainSettings {
            early_stopping_patience: 10,
            ..paper(0.0)
        };
        let mut p = Plateau::new(1.0, &settings);
        p.observe(1.0);
        let v: Vec<Verdict> = (0..10).map(|_| p.observe(2.0)).collect();
        assert_eq!(v[2].learning_rate, 0.5);
        assert_eq!(v[5].learning_rate, 0.25);
        assert_eq!(v[8].learning_rate, 0.125);
        assert!(!v[8].stop && v[9].stop);
    }

    #[test]
    fn divergence_is_a_loss_above_the_untrained_or_ten_times_the_first_for_the_patience() {
        let verdicts = |losses: &[f64]| -> Vec<bool> {
            let mut w = DivergenceWatch::new(0.4, 3);
            losses
                .iter()
                .enumerate()
                .map(|(i, l)| w.observe(i + 1, *l).is_some())
                .collect()
        };
        // Never better than the untrained network: diverged at the third such epoch.
        assert_eq!(verdicts(&[0.9, 0.8, 0.85]), [false, false, true]);
        // Learnt (0.02), then blew up past 10 × 0.02 and stayed there.
        assert_eq!(
            verdicts(&[0.02, 0.01, 0.3, 0.3, 0.3]),
            [false, false, false, false, true]
        );
        // An excursion that comes back resets the count; a learning run never diverges.
        assert_eq!(verdicts(&[0.9, 0.9, 0.1, 0.9, 0.9, 0.05]), [false; 6]);
        assert_eq!(verdicts(&[0.3, 0.1, 0.05, 0.04, 0.04]), [false; 5]);
        // A non-finite loss at once.
        assert_eq!(verdicts(&[0.3, f64::NAN]), [false, true]);
        assert!(
            DivergenceWatch::new(0.4, 3)
                .observe(1, f64::INFINITY)
                .unwrap()
                .contains("inf")
        );
    }

    #[test]
    fn nan_validation_loss_is_never_an_improvement() {
        let v = run(&[1.0, f64::NAN]);
        assert!(!v[1].improved);
    }

    #[test]
    fn settings_are_validated_by_field() {
        let bad = TrainSettings {
            learning_rate: LearningRate::Fixed(-1.0),
            ..TrainSettings::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("learning_rate")
        );
        let bad = TrainSettings {
            plateau_factor: 1.5,
            ..TrainSettings::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("plateau_factor")
        );
        assert!(TrainSettings::default().validate().is_ok());
    }

    #[test]
    fn seed_streams_differ() {
        assert_ne!(seed_stream(0, 0), seed_stream(0, 1));
        assert_ne!(seed_stream(1, 0), seed_stream(0, 1));
        assert_eq!(seed_stream(5, 2), seed_stream(5, 2));
    }
}
