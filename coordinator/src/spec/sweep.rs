//! The spec of a sweep: datasets × a grid of networks, with the training and evaluation
//! every cell gets.

use super::Spec;
use crate::{Error, Result};
use fleet_types::cell::CellSettings;
use fleet_types::dataset::SplitSpec;
use fleet_types::evaluation::EvaluationSettings;
use fleet_types::evaluation::aggregation::Pick;
use fleet_types::lr_finder::LrFinderSettings;
use fleet_types::mlp::{Activation, MlpSpec};
use fleet_types::training::{LearningRate, TrainSettings};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The paper's largest network is 1000 units × 10 layers; a little headroom, no more, so a
/// typo cannot queue a network that no trainer can hold.
pub const MAX_UNITS: u64 = 4096;
pub const MAX_LAYERS: u64 = 32;
/// More cells than the paper's full grid (5 × 10 × 2 per objective) by a wide margin.
pub const MAX_CELLS: usize = 2000;
const MAX_NAME_LEN: usize = 200;

/// A sweep as `POST /api/v1/sweeps` asks for it (`priority` and `preset` aside) and as it is
/// stored, every default filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// A label, at most 200 bytes.
    #[serde(default)]
    #[schema(max_length = 200)]
    pub name: String,
    /// Ids of the datasets to train on, distinct (not cancelled; running ones are waited
    /// for).
    #[schema(min_items = 1)]
    pub datasets: Vec<i64>,
    /// The networks trained on each dataset.
    pub grid: Grid,
    /// How each cell trains (default the paper's settings).
    #[serde(default)]
    pub training: Training,
    /// How each trained cell is evaluated (default the paper's protocol).
    #[serde(default)]
    pub evaluation: Evaluation,
    /// On-policy aggregation (DAgger): after each round's network is trained and evaluated,
    /// it is flown from fresh starts, the visited states it did worst at are solved by the
    /// fleet, and the next round trains on every round's trajectories. Needs one dataset and
    /// one network; each round is a cell (cell r is round r). Absent: a plain sweep.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "super::present"
    )]
    #[schema(nullable = false)]
    pub aggregation: Option<Aggregation>,
}

/// The rounds of an on-policy aggregation sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Aggregation {
    /// Rounds after the first training, 1..=50: the sweep trains rounds + 1 networks.
    #[schema(minimum = 1, maximum = 50)]
    pub rounds: u32,
    /// Trajectories solved per round, 1..=`--max-trajectories` (at most one state per
    /// flight).
    #[schema(minimum = 1)]
    pub solves_per_round: u64,
    /// Fresh starts flown per round, at least `solves_per_round` and at most 100000
    /// (default 4 × `solves_per_round`, at most 100000).
    #[serde(default, deserialize_with = "super::present")]
    #[schema(minimum = 1, maximum = 100000, nullable = false)]
    pub flights_per_round: Option<u64>,
    /// Which visited states are solved: `drift` (farthest from the training data),
    /// `failure` (on the flights that failed or ended farthest from the goal, the default)
    /// or `cost` (on the costliest flights).
    #[serde(default = "default_pick")]
    pub pick: Pick,
}

fn default_pick() -> Pick {
    Pick::Failure
}

pub const MAX_ROUNDS: u32 = 50;
pub const MAX_FLIGHTS: u64 = 100_000;

/// The networks of a sweep: every combination of these, per dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Units per hidden layer, each 1..=4096, distinct.
    #[schema(min_items = 1)]
    pub units: Vec<usize>,
    /// Hidden layers, each 1..=32, distinct.
    #[schema(min_items = 1)]
    pub layers: Vec<usize>,
    /// Distinct activations.
    #[schema(min_items = 1)]
    pub activations: Vec<Activation>,
}

/// How every cell trains: the paper's settings (`TrainSettings`, `SplitSpec`) unless
/// overridden, field by field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(default)]
pub struct Training {
    /// Minibatch size, 1..=1048576.
    #[schema(minimum = 1, maximum = 1048576)]
    pub batch_size: usize,
    /// 1..=10000.
    #[schema(minimum = 1, maximum = 10000)]
    pub max_epochs: usize,
    /// Epochs without progress before training stops, 1..=1000.
    #[schema(minimum = 1, maximum = 1000)]
    pub early_stopping_patience: usize,
    /// Epochs without progress before the rate is cut, 1..=1000.
    #[schema(minimum = 1, maximum = 1000)]
    pub plateau_patience: usize,
    /// The cut, strictly between 0 and 1.
    pub plateau_factor: f64,
    /// Decrease of the validation loss below which an epoch is no progress for the
    /// plateau schedule, ≥ 0.
    pub plateau_min_delta: f64,
    /// The same for early stopping, ≥ 0.
    pub early_stopping_min_delta: f64,
    pub learning_rate: Rate,
    /// The sweep's seed; each cell draws its own from it and its network.
    pub seed: u64,
    /// Seed of the train / validation / test split.
    pub split_seed: u64,
    /// Share of the converged trajectories held out for test, strictly between 0 and 1.
    pub test_fraction: f64,
    /// Share of the rest that tracks training, strictly between 0 and 1.
    pub validation_fraction: f64,
    /// Tries after the first when a cell diverges, each at a tenth of the previous rate,
    /// 0..=5 (default 2). Left out of the stored spec at its default, so that sweeps stored
    /// before it existed are found again by their spec.
    #[serde(skip_serializing_if = "is_default_retries")]
    #[schema(minimum = 0, maximum = 5)]
    pub divergence_retries: usize,
}

fn is_default_retries(n: &usize) -> bool {
    *n == TrainSettings::default().divergence_retries
}

/// The initial learning rate: a positive number, or `"find"` for the range test's
/// suggestion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged, expecting = "a positive number or \"find\"")]
pub enum Rate {
    Fixed(f64),
    Find(Find),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Find {
    Find,
}

/// Algorithm 1's N and the stability horizon; the rest keeps the paper's protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(default)]
pub struct Evaluation {
    /// N, test trajectories flown, 1..=100000.
    #[schema(minimum = 1, maximum = 100000)]
    pub trajectories: usize,
    /// Seconds flown at the end to measure stability, in (0, 3600].
    #[schema(maximum = 3600)]
    pub horizon_s: f64,
}

/// One cell of the grid, in the order cells are numbered: dataset-major, then units,
/// layers, activation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellKey {
    pub dataset_id: i64,
    pub spec: MlpSpec,
}

impl Default for Training {
    fn default() -> Self {
        let (t, split) = (TrainSettings::default(), SplitSpec::default());
        Self {
            batch_size: t.batch_size,
            max_epochs: t.max_epochs,
            early_stopping_patience: t.early_stopping_patience,
            plateau_patience: t.plateau_patience,
            plateau_factor: t.plateau_factor,
            plateau_min_delta: t.plateau_min_delta,
            early_stopping_min_delta: t.early_stopping_min_delta,
            learning_rate: match t.learning_rate {
                LearningRate::Fixed(lr) => Rate::Fixed(lr),
                LearningRate::Find(_) => Rate::Find(Find::Find),
            },
            seed: t.seed,
            split_seed: split.seed,
            test_fraction: split.test_fraction,
            validation_fraction: split.validation_fraction,
            divergence_retries: t.divergence_retries,
        }
    }
}

impl Training {
    fn settings(&self) -> (TrainSettings, SplitSpec) {
        let training = TrainSettings {
            batch_size: self.batch_size,
            max_epochs: self.max_epochs,
            early_stopping_patience: self.early_stopping_patience,
            plateau_patience: self.plateau_patience,
            plateau_factor: self.plateau_factor,
            plateau_min_delta: self.plateau_min_delta,
            early_stopping_min_delta: self.early_stopping_min_delta,
            learning_rate: match self.learning_rate {
                Rate::Fixed(lr) => LearningRate::Fixed(lr),
                Rate::Find(Find::Find) => LearningRate::Find(LrFinderSettings::default()),
            },
            seed: self.seed,
            divergence_retries: self.divergence_retries,
            ..TrainSettings::default()
        };
        let split = SplitSpec {
            test_fraction: self.test_fraction,
            validation_fraction: self.validation_fraction,
            seed: self.split_seed,
        };
        (training, split)
    }
}

impl Default for Evaluation {
    fn default() -> Self {
        let e = EvaluationSettings::default();
        Self {
            trajectories: e.trajectories,
            horizon_s: e.stability.horizon,
        }
    }
}

impl Evaluation {
    fn settings(&self) -> EvaluationSettings {
        let mut settings = EvaluationSettings::default().with_trajectories(self.trajectories);
        settings.stability.horizon = self.horizon_s;
        settings
    }
}

impl Spec for SweepSpec {
    /// `--max-trajectories`, the most an aggregation round may solve.
    type Limits = u64;
    const STORED: u64 = u64::MAX;
    const PRESETS: &'static [&'static str] = &crate::preset::SWEEPS;

    fn preset(name: &str) -> Option<serde_json::Value> {
        crate::preset::sweep(name)
    }

    fn validate(&mut self, &max_trajectories: &u64) -> Result<()> {
        if self.name.len() > MAX_NAME_LEN {
            return Err(Error::invalid(
                "name",
                format!("expected a string of at most {MAX_NAME_LEN} bytes"),
            ));
        }
        distinct("datasets", &self.datasets, |&id| {
            (id > 0)
                .then_some(())
                .ok_or(format!("expected a dataset id, got {id}"))
        })?;
        let g = &self.grid;
        distinct("grid.units", &g.units, |&n| count(n, MAX_UNITS))?;
        distinct("grid.layers", &g.layers, |&n| count(n, MAX_LAYERS))?;
        distinct("grid.activations", &g.activations, |_| Ok(()))?;
        let cells = self.datasets.len() * g.units.len() * g.layers.len() * g.activations.len();
        if cells > MAX_CELLS {
            return Err(Error::invalid(
                "grid",
                format!("{cells} cells is more than the {MAX_CELLS} a sweep may have"),
            ));
        }
        let t = &self.training;
        for (field, n, max) in [
            ("batch_size", t.batch_size, 1 << 20),
            ("max_epochs", t.max_epochs, 10_000),
            ("early_stopping_patience", t.early_stopping_patience, 1000),
            ("plateau_patience", t.plateau_patience, 1000),
        ] {
            count(n, max).map_err(|reason| Error::invalid(format!("training.{field}"), reason))?;
        }
        let named = |e: fleet_types::Error| match e {
            fleet_types::Error::Setting { field, reason } => {
                Error::invalid(format!("training.{field}"), reason)
            }
            other => Error::invalid("training", other.to_string()),
        };
        let (training, split) = t.settings();
        training.validate().map_err(named)?;
        split.validate().map_err(named)?;
        let e = &self.evaluation;
        count(e.trajectories, 100_000)
            .map_err(|reason| Error::invalid("evaluation.trajectories", reason))?;
        if !(e.horizon_s > 0.0 && e.horizon_s <= 3600.0) {
            return Err(Error::invalid(
                "evaluation.horizon_s",
                format!(
                    "expected a number of seconds in (0, 3600], got {}",
                    e.horizon_s
                ),
            ));
        }
        if let Some(a) = &mut self.aggregation {
            a.validate(max_trajectories, self.datasets.len(), cells)?;
        }
        Ok(())
    }
}

impl Aggregation {
    /// Checks the rounds against `--max-trajectories` and the sweep's shape, and fills in the
    /// flights.
    fn validate(&mut self, max_trajectories: u64, datasets: usize, cells: usize) -> Result<()> {
        if datasets != 1 {
            return Err(Error::invalid(
                "datasets",
                format!("an aggregation sweep grows one dataset, got {datasets}"),
            ));
        }
        if cells != 1 {
            return Err(Error::invalid(
                "grid",
                format!("an aggregation sweep trains one network per round, the grid has {cells}"),
            ));
        }
        if !(1..=MAX_ROUNDS).contains(&self.rounds) {
            return Err(Error::invalid(
                "aggregation.rounds",
                format!(
                    "expected an integer in 1..={MAX_ROUNDS}, got {}",
                    self.rounds
                ),
            ));
        }
        if !(1..=max_trajectories).contains(&self.solves_per_round) {
            return Err(Error::invalid(
                "aggregation.solves_per_round",
                format!(
                    "expected an integer in 1..={max_trajectories} (--max-trajectories), got {}",
                    self.solves_per_round
                ),
            ));
        }
        let flights = self
            .flights_per_round
            .unwrap_or((4 * self.solves_per_round).min(MAX_FLIGHTS));
        if !(self.solves_per_round..=MAX_FLIGHTS).contains(&flights) {
            return Err(Error::invalid(
                "aggregation.flights_per_round",
                format!(
                    "expected an integer in {}..={MAX_FLIGHTS} (at least solves_per_round), got {flights}",
                    self.solves_per_round
                ),
            ));
        }
        self.flights_per_round = Some(flights);
        Ok(())
    }

    /// Fresh starts flown per round (filled in once validated).
    pub fn flights(&self) -> u64 {
        self.flights_per_round.unwrap_or(self.solves_per_round)
    }
}

/// A non-empty list of distinct items, each passing `check`.
fn distinct<T: PartialEq>(
    name: &str,
    items: &[T],
    check: impl Fn(&T) -> Result<(), String>,
) -> Result<()> {
    if items.is_empty() {
        return Err(Error::invalid(name, "expected a non-empty list"));
    }
    for (i, item) in items.iter().enumerate() {
        check(item).map_err(|reason| Error::invalid(format!("{name}[{i}]"), reason))?;
        if items[..i].contains(item) {
            return Err(Error::invalid(format!("{name}[{i}]"), "listed twice"));
        }
    }
    Ok(())
}

fn count(n: usize, max: u64) -> Result<(), String> {
    if (1..=max).contains(&(n as u64)) {
        Ok(())
    } else {
        Err(format!("expected an integer in 1..={max}, got {n}"))
    }
}

impl SweepSpec {
    /// What every cell is trained and evaluated with.
    pub fn settings(&self) -> CellSettings {
        let (training, split) = self.training.settings();
        CellSettings {
            training,
            split,
            evaluation: self.evaluation.settings(),
        }
    }

    /// Every cell, numbered by position in this list.
    pub fn cells(&self) -> Vec<CellKey> {
        let mut cells = Vec::new();
        for &dataset_id in &self.datasets {
            for &units in &self.grid.units {
                for &layers in &self.grid.layers {
                    for &activation in &self.grid.activations {
                        cells.push(CellKey {
                            dataset_id,
                            spec: MlpSpec {
                                units,
                                layers,
                                activation,
                            },
                        });
                    }
                }
            }
        }
        cells
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Body, from_stored, stored};

    fn parse(body: &str) -> Result<SweepSpec> {
        Body::<SweepSpec>::parse(body.as_bytes(), &1000).map(|b| b.spec)
    }

    fn field_of(body: &str) -> String {
        match parse(body) {
            Err(Error::Invalid { field, .. }) => field,
            other => panic!("{body}: expected a field error, got {other:?}"),
        }
    }

    const GRID: &str =
        r#""grid":{"units":[32,64],"layers":[1,2],"activations":["relu","softplus"]}"#;

    #[test]
    fn defaults_fill_a_minimal_spec_and_round_trip() {
        let spec = parse(&format!(r#"{{"datasets":[1,2],{GRID}}}"#)).unwrap();
        let settings = spec.settings();
        assert_eq!(settings.training, TrainSettings::default());
        assert_eq!(settings.split, SplitSpec::default());
        assert_eq!(settings.evaluation, EvaluationSettings::default());
        let cells = spec.cells();
        assert_eq!(cells.len(), 16);
        assert_eq!(cells[0].dataset_id, 1);
        assert_eq!(cells[8].dataset_id, 2);
        assert_eq!(cells[1].spec.activation, Activation::Softplus);
        let again: SweepSpec = from_stored(&stored(&spec).unwrap()).unwrap();
        assert_eq!(again, spec);
        let fixed = parse(&format!(
            r#"{{"datasets":[1],{GRID},"training":{{"learning_rate":0.001,"max_epochs":3}}}}"#
        ))
        .unwrap();
        assert_eq!(
            fixed.settings().training.learning_rate,
            LearningRate::Fixed(0.001)
        );
        let again: SweepSpec = from_stored(&stored(&fixed).unwrap()).unwrap();
        assert_eq!(again, fixed);
    }

    /// Stored specs are looked up by their text (`sweep::find`), so the text of a request is
    /// what the hand-written serialisation before the typed specs stored, byte for byte.
    #[test]
    fn stored_text_is_unchanged_from_earlier_releases() {
        for (body, text) in [
            (
                r#"{"datasets":[1,2],"grid":{"units":[32,64],"layers":[1,2],"activations":["relu","softplus"]}}"#,
                r#"{"datasets":[1,2],"evaluation":{"horizon_s":30.0,"trajectories":100},"grid":{"activations":["relu","softplus"],"layers":[1,2],"units":[32,64]},"name":"","training":{"batch_size":512,"early_stopping_min_delta":0.0,"early_stopping_patience":5,"learning_rate":"find","max_epochs":100,"plateau_factor":0.5,"plateau_min_delta":0.0,"plateau_patience":3,"seed":0,"split_seed":0,"test_fraction":0.1,"validation_fraction":0.1111111111111111}}"#,
            ),
            (
                r#"{"name":"fixed","datasets":[3],"grid":{"units":[8],"layers":[3],"activations":["softplus"]},"training":{"batch_size":64,"max_epochs":3,"early_stopping_patience":2,"plateau_patience":1,"plateau_factor":0.25,"plateau_min_delta":0.001,"early_stopping_min_delta":0,"learning_rate":0.001,"seed":9,"split_seed":4,"test_fraction":0.2,"validation_fraction":0.125},"evaluation":{"trajectories":5,"horizon_s":12}}"#,
                r#"{"datasets":[3],"evaluation":{"horizon_s":12.0,"trajectories":5},"grid":{"activations":["softplus"],"layers":[3],"units":[8]},"name":"fixed","training":{"batch_size":64,"early_stopping_min_delta":0.0,"early_stopping_patience":2,"learning_rate":0.001,"max_epochs":3,"plateau_factor":0.25,"plateau_min_delta":0.001,"plateau_patience":1,"seed":9,"split_seed":4,"test_fraction":0.2,"validation_fraction":0.125}}"#,
            ),
            (
                r#"{"preset":"demo","datasets":[1]}"#,
                r#"{"datasets":[1],"evaluation":{"horizon_s":20.0,"trajectories":20},"grid":{"activations":["relu","softplus"],"layers":[1,2],"units":[32,64]},"name":"demo","training":{"batch_size":512,"early_stopping_min_delta":0.0,"early_stopping_patience":5,"learning_rate":"find","max_epochs":60,"plateau_factor":0.5,"plateau_min_delta":0.0,"plateau_patience":3,"seed":0,"split_seed":0,"test_fraction":0.1,"validation_fraction":0.1111111111111111}}"#,
            ),
            (
                r#"{"preset":"paper","datasets":[1,2],"name":"reproduce 100-3-relu","evaluation":{"trajectories":100}}"#,
                r#"{"datasets":[1,2],"evaluation":{"horizon_s":30.0,"trajectories":100},"grid":{"activations":["relu","softplus"],"layers":[1,2,3,4,5,6,7,8,9,10],"units":[50,100,200,500,1000]},"name":"reproduce 100-3-relu","training":{"batch_size":512,"early_stopping_min_delta":0.0,"early_stopping_patience":5,"learning_rate":"find","max_epochs":1000,"plateau_factor":0.5,"plateau_min_delta":0.0001,"plateau_patience":3,"seed":0,"split_seed":0,"test_fraction":0.1,"validation_fraction":0.1111111111111111}}"#,
            ),
        ] {
            assert_eq!(stored(&parse(body).unwrap()).unwrap(), text, "{body}");
        }
    }

    const ONE: &str = r#""grid":{"units":[8],"layers":[1],"activations":["relu"]}"#;

    fn agg(grid: &str, aggregation: &str) -> String {
        format!(r#"{{"datasets":[1],{grid},"aggregation":{aggregation}}}"#)
    }

    #[test]
    fn an_aggregation_fills_its_flights_and_round_trips() {
        let spec = parse(&agg(
            ONE,
            r#"{"rounds":5,"solves_per_round":200,"pick":"drift"}"#,
        ))
        .unwrap();
        let a = spec.aggregation.clone().unwrap();
        assert_eq!((a.rounds, a.flights(), a.pick), (5, 800, Pick::Drift));
        let text = stored(&spec).unwrap();
        assert!(
            text.contains(r#""aggregation":{"flights_per_round":800,"pick":"drift","rounds":5,"solves_per_round":200}"#),
            "{text}"
        );
        let again: SweepSpec = from_stored(&text).unwrap();
        assert_eq!(again, spec);
        let default = parse(&agg(ONE, r#"{"rounds":1,"solves_per_round":30000}"#));
        assert!(default.is_err(), "beyond --max-trajectories");
    }

    #[test]
    fn bad_specs_name_their_field() {
        let t = |training: &str| format!(r#"{{"datasets":[1],{GRID},"training":{training}}}"#);
        for (body, field) in [
            (format!(r#"{{{GRID}}}"#), "datasets"),
            (format!(r#"{{"datasets":[],{GRID}}}"#), "datasets"),
            (format!(r#"{{"datasets":[1,1],{GRID}}}"#), "datasets[1]"),
            (format!(r#"{{"datasets":["a"],{GRID}}}"#), "datasets[0]"),
            (format!(r#"{{"datasets":[0],{GRID}}}"#), "datasets[0]"),
            (format!(r#"{{"name":null,"datasets":[1],{GRID}}}"#), "name"),
            (
                format!(r#"{{"name":"{}","datasets":[1],{GRID}}}"#, "n".repeat(201)),
                "name",
            ),
            (r#"{"datasets":[1]}"#.to_owned(), "grid"),
            (r#"{"datasets":[1],"grid":3}"#.to_owned(), "grid"),
            (
                r#"{"datasets":[1],"grid":{"units":[0],"layers":[1],"activations":["relu"]}}"#
                    .to_owned(),
                "grid.units[0]",
            ),
            (
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[99],"activations":["relu"]}}"#
                    .to_owned(),
                "grid.layers[0]",
            ),
            (
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1],"activations":["tanh"]}}"#
                    .to_owned(),
                "grid.activations[0]",
            ),
            (
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1],"activations":["relu","relu"]}}"#
                    .to_owned(),
                "grid.activations[1]",
            ),
            (
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1]}}"#.to_owned(),
                "grid.activations",
            ),
            (
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1],"activations":["relu"],"x":1}}"#
                    .to_owned(),
                "grid.x",
            ),
            (
                r#"{"datasets":[1,2,3,4,5,6,7,8,9,10,11],"grid":{"units":[1,2,3,4,5,6,7,8,9,10],"layers":[1,2,3,4,5,6,7,8,9,10],"activations":["relu","softplus"]},"training":{}}"#
                    .to_owned(),
                "grid",
            ),
            (t(r#"{"batch_size":0}"#), "training.batch_size"),
            (t(r#"{"batch_size":1.5}"#), "training.batch_size"),
            (t(r#"{"learning_rate":-1}"#), "training.learning_rate"),
            (t(r#"{"learning_rate":"fast"}"#), "training.learning_rate"),
            (t(r#"{"plateau_factor":2}"#), "training.plateau_factor"),
            (t(r#"{"test_fraction":1.5}"#), "training.test_fraction"),
            (t(r#"{"epochs":5}"#), "training.epochs"),
            (t("3"), "training"),
            (t("null"), "training"),
            (
                format!(r#"{{"datasets":[1],{GRID},"evaluation":{{"horizon_s":0}}}}"#),
                "evaluation.horizon_s",
            ),
            (
                format!(r#"{{"datasets":[1],{GRID},"evaluation":{{"trajectories":0}}}}"#),
                "evaluation.trajectories",
            ),
            (format!(r#"{{"datasets":[1],{GRID},"colour":1}}"#), "colour"),
            (agg(ONE, r#"{"rounds":0,"solves_per_round":5}"#), "aggregation.rounds"),
            (agg(ONE, r#"{"rounds":51,"solves_per_round":5}"#), "aggregation.rounds"),
            (
                agg(ONE, r#"{"rounds":2,"solves_per_round":0}"#),
                "aggregation.solves_per_round",
            ),
            (
                agg(ONE, r#"{"rounds":2,"solves_per_round":1001}"#),
                "aggregation.solves_per_round",
            ),
            (
                agg(ONE, r#"{"rounds":2,"solves_per_round":5,"flights_per_round":4}"#),
                "aggregation.flights_per_round",
            ),
            (
                agg(ONE, r#"{"rounds":2,"solves_per_round":5,"pick":"worst"}"#),
                "aggregation.pick",
            ),
            (agg(ONE, r#"{"rounds":2}"#), "aggregation.solves_per_round"),
            (agg(ONE, "null"), "aggregation"),
            (agg(GRID, r#"{"rounds":2,"solves_per_round":5}"#), "grid"),
            (
                format!(
                    r#"{{"datasets":[1,2],{ONE},"aggregation":{{"rounds":2,"solves_per_round":5}}}}"#
                ),
                "datasets",
            ),
            ("[1]".to_owned(), "body"),
        ] {
            assert_eq!(field_of(&body), field, "{body}");
        }
    }
}
