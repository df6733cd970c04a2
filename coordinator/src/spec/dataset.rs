//! The spec of a dataset: M tasks of a registered problem (an initial state drawn from a seed
//! inside a box, and the problem's fixed target or a goal drawn from its goal box), solved for
//! one of its objectives, in shards and jobs of a size.

use super::Spec;
use crate::{Error, Result};
use serde::de::{self, Deserializer};
use serde::{Deserialize, Serialize, Serializer};
use std::collections::BTreeMap;
use std::iter::Take;
use utoipa::ToSchema;
use utoipa::openapi::schema::{AdditionalProperties, ArrayBuilder, Object, ObjectBuilder, Type};
use worker::problem::{self, Goal, ObjectiveSpec, Problem, StateBox, Tasks};

pub const MAX_NODES: u64 = 500;
pub const MAX_SHARD_SIZE: u64 = 50_000;
pub const MAX_JOB_SIZE: u64 = 1_000;
const DEFAULT_SHARD_SIZE: u64 = 1_000;
/// Each job costs a lease and a submission round trip; 8 trajectories amortise them well
/// (see `coordinator bench-ingest --job-size`) while keeping a lost job cheap to redo.
const DEFAULT_JOB_SIZE: u64 = 8;
/// How far a `bounds` override may reach beyond the problem's own box of starts, where a
/// state has no path bound: every sample, grid and cost then stays a sensible finite number
/// (the quadcopter's ±10 m become ±1000 m).
const BOX_REACH: f64 = 100.0;

/// A dataset as `POST /api/v1/datasets` asks for it (`priority` and `preset` aside) and as it
/// is stored and shown, every default filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// A registered problem (`GET /api/v1/problems`), default `quadcopter`. Not stored for
    /// the quadcopter, so the specs stored before problems were named keep their text.
    #[serde(
        default = "default_problem",
        skip_serializing_if = "is_default_problem"
    )]
    #[schema(default = "quadcopter")]
    pub problem: String,
    /// One of the problem's objectives: the quadcopter's `qoc` (quadratic) or `toc`
    /// (time-optimal), the cart-pole's `energy-time`, the quadrotors' `energy`.
    pub objective: String,
    /// M, the number of trajectories, 1..=`--max-trajectories`.
    #[schema(minimum = 1)]
    pub trajectories: u64,
    /// K, 3..=500 (default the objective's: the quadcopter's 30); each trajectory has 2K−1
    /// grid points. Always given once validated.
    #[serde(default, deserialize_with = "given_nodes")]
    #[schema(minimum = 3, maximum = 500)]
    pub nodes: u32,
    /// Seed of the task sampler.
    pub seed: u64,
    /// Per-state `[lower, upper]` overrides of the problem's box of starts, keyed by its
    /// state names, e.g. `{"z": [-3, 3]}`; every state once validated.
    #[serde(default)]
    #[schema(schema_with = bounds_schema)]
    pub bounds: BTreeMap<String, Interval>,
    /// Per-state overrides of a fixed target (the quadcopter's origin), e.g. `{"x": 1}`;
    /// every state once validated. Refused for a problem whose goals are sampled.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "super::present"
    )]
    #[schema(schema_with = target_schema)]
    pub target: Option<BTreeMap<String, f64>>,
    /// Trajectories per shard, 1..=50000 (default 1000).
    #[serde(default = "default_shard_size")]
    #[schema(minimum = 1, maximum = 50000)]
    pub shard_size: u64,
    /// Trajectories per job, 1..=1000 and at most `shard_size` (default 8, or `shard_size`
    /// when smaller; always given once validated).
    #[serde(default, deserialize_with = "super::present")]
    #[schema(minimum = 1, maximum = 1000, nullable = false)]
    pub job_size: Option<u64>,
    /// Set by the coordinator, never by a request: the on-policy aggregation round that
    /// added this dataset. Its tasks are the states that round picked, not draws from `seed`.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "super::present"
    )]
    #[schema(read_only, nullable = false)]
    pub lineage: Option<Lineage>,
    /// A trained cell of this problem whose policy starts every solve (its closed-loop
    /// rollout; the straight line where that fails), e.g. `{"sweep": 3, "cell": 0}`. The
    /// optima and their validation are the same; only the solver's work differs.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "super::present"
    )]
    #[schema(nullable = false)]
    pub warm_start_model: Option<ModelRef>,
}

/// Where an aggregation round's dataset comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Lineage {
    /// The aggregation sweep.
    pub sweep: i64,
    /// Its round, from 1 (round 0 trains on the sweep's own dataset).
    pub round: u32,
    /// The previous round's dataset (round 1's is the sweep's own).
    pub parent: i64,
}

/// A finished cell's model: the sweep's id and the cell's index in its grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ModelRef {
    pub sweep: u64,
    pub cell: u32,
}

/// What a leased job of a warm-started dataset carries: the model and its files' digests,
/// taken when the dataset was created.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WarmStartDigests {
    pub card_sha256: String,
    pub weights_sha256: String,
}

fn default_problem() -> String {
    problem::DEFAULT.to_owned()
}

fn is_default_problem(name: &str) -> bool {
    name == problem::DEFAULT
}

/// `nodes` as given: 0 stands for "not given" until validation fills in the objective's, so
/// a 0 that is sent is refused here rather than taken for the default.
fn given_nodes<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    match u32::deserialize(d)? {
        0 => Err(de::Error::custom(format!("0 is outside 3..={MAX_NODES}"))),
        n => Ok(n),
    }
}

fn default_shard_size() -> u64 {
    DEFAULT_SHARD_SIZE
}

impl Spec for DatasetSpec {
    /// `--max-trajectories`.
    type Limits = u64;
    const STORED: u64 = u64::MAX;
    const PRESETS: &'static [&'static str] = &crate::preset::DATASETS;

    fn preset(name: &str) -> Option<serde_json::Value> {
        crate::preset::dataset(name)
    }

    fn validate(&mut self, &max_trajectories: &u64) -> Result<()> {
        let problem = problem::by_name(&self.problem)?;
        let objective = problem.spec().objective(&self.objective)?;
        within("trajectories", self.trajectories, 1, max_trajectories)?;
        if self.nodes == 0 {
            self.nodes = objective.nodes as u32;
        }
        within("nodes", self.nodes.into(), 3, MAX_NODES)?;
        within("shard_size", self.shard_size, 1, MAX_SHARD_SIZE)?;
        // A job never spans two shards, so a larger one could not be made: refused when
        // asked for, and the default shrinks to a small shard.
        let job_size = self.job_size();
        within("job_size", job_size, 1, MAX_JOB_SIZE.min(self.shard_size))?;
        self.job_size = Some(job_size);
        self.bounds = check_bounds(problem, &self.bounds)?;
        self.target = check_target(problem, &self.bounds, self.target.as_ref())?;
        Ok(())
    }
}

impl DatasetSpec {
    /// Refuses what only the coordinator may set (`lineage`) in a request's spec.
    pub fn check_request(&self) -> Result<()> {
        if self.lineage.is_some() {
            return Err(Error::invalid(
                "lineage",
                "set by the coordinator for the datasets an aggregation sweep adds; a request cannot give it",
            ));
        }
        Ok(())
    }

    pub fn shards(&self) -> u64 {
        self.trajectories.div_ceil(self.shard_size)
    }

    /// Trajectories per job: as asked, or the default for the shard size (a validated spec
    /// always has it filled in).
    pub fn job_size(&self) -> u64 {
        self.job_size
            .unwrap_or(DEFAULT_JOB_SIZE.min(self.shard_size))
    }

    /// The problem, from the registry.
    pub fn problem(&self) -> Result<&'static dyn Problem> {
        Ok(problem::by_name(&self.problem)?)
    }

    /// The objective, from the problem's.
    pub fn objective(&self) -> Result<&'static ObjectiveSpec> {
        Ok(self.problem()?.spec().objective(&self.objective)?)
    }

    /// Grid points per trajectory, 2K−1.
    pub fn points(&self) -> usize {
        2 * self.nodes as usize - 1
    }

    /// Whether each trajectory has a goal of its own, drawn from the problem's goal box.
    pub fn sampled_goals(&self) -> Result<bool> {
        Ok(matches!(self.problem()?.spec().goal, Goal::Sampled { .. }))
    }

    /// The box of starts in the problem's state order: the problem's, with `bounds` over it.
    pub fn initial_box(&self) -> Result<StateBox> {
        let problem = self.problem()?;
        let mut b = problem.spec().initial.clone();
        for (i, v) in problem.spec().states.iter().enumerate() {
            if let Some(Interval([lower, upper])) = self.bounds.get(v.name) {
                (b.lower[i], b.upper[i]) = (*lower, *upper);
            }
        }
        Ok(b)
    }

    /// The fixed target in the problem's state order, `target` over the problem's; `None`
    /// where goals are sampled.
    pub fn target(&self) -> Result<Option<Vec<f64>>> {
        let problem = self.problem()?;
        let Goal::Fixed { target } = &problem.spec().goal else {
            return Ok(None);
        };
        let given = self.target.as_ref();
        Ok(Some(
            problem
                .spec()
                .states
                .iter()
                .zip(target)
                .map(|(v, &t)| given.and_then(|g| g.get(v.name)).copied().unwrap_or(t))
                .collect(),
        ))
    }

    /// The M tasks, drawn one at a time as the problem draws them (`ProblemSpec::tasks`) from
    /// this spec's box and target: the quadcopter's starts are those it has always drawn for a
    /// seed.
    pub fn tasks(&self) -> Result<Take<Tasks>> {
        if let Some(l) = self.lineage {
            return Err(Error::Internal(format!(
                "the tasks of aggregation round {} of sweep {} are its picks, not a seed's draws",
                l.round, l.sweep
            )));
        }
        let mut spec = self.problem()?.spec().clone();
        spec.initial = self.initial_box()?;
        if let Some(target) = self.target()? {
            spec.goal = Goal::Fixed { target };
        }
        Ok(spec.tasks(self.seed).take(self.trajectories as usize))
    }
}

fn within(field: &str, n: u64, min: u64, max: u64) -> Result<()> {
    if n < min || n > max {
        return Err(Error::invalid(
            field,
            format!("{n} is outside {min}..={max}"),
        ));
    }
    Ok(())
}

/// The index of state `name` of `problem`; the error names `field.name` and lists the states.
fn state_index(problem: &dyn Problem, field: &str, name: &str) -> Result<usize> {
    let states = &problem.spec().states;
    states.iter().position(|v| v.name == name).ok_or_else(|| {
        let known: Vec<&str> = states.iter().map(|v| v.name).collect();
        Error::invalid(
            format!("{field}.{name}"),
            format!(
                "problem {} has no state {name:?}; its states are {}",
                problem.name(),
                known.join(", ")
            ),
        )
    })
}

/// Every state's `[lower, upper]`: the given ones over the problem's box. Each given one is
/// finite, ordered, within the state's path bounds (a start outside them has no feasible
/// point at t = 0) and, where those are open, within [`BOX_REACH`] times the problem's box.
fn check_bounds(
    problem: &dyn Problem,
    given: &BTreeMap<String, Interval>,
) -> Result<BTreeMap<String, Interval>> {
    let spec = problem.spec();
    for (name, &Interval([lower, upper])) in given {
        let i = state_index(problem, "bounds", name)?;
        let field = format!("bounds.{name}");
        let state = &spec.states[i];
        if !lower.is_finite() || !upper.is_finite() {
            return Err(Error::invalid(field, "bounds must be finite numbers"));
        }
        if lower > upper {
            return Err(Error::invalid(
                field,
                format!("lower {lower} is above upper {upper}"),
            ));
        }
        if lower < state.lower || upper > state.upper {
            return Err(Error::invalid(
                field,
                format!(
                    "[{lower}, {upper}] reaches beyond the state's bounds [{}, {}] {}",
                    state.lower, state.upper, state.unit
                ),
            ));
        }
        let (l, u) = (spec.initial.lower[i], spec.initial.upper[i]);
        let reach = BOX_REACH * l.abs().max(u.abs()).max(1.0);
        if lower < -reach || upper > reach {
            return Err(Error::invalid(
                field,
                format!(
                    "[{lower}, {upper}] reaches beyond ±{reach} {}, {BOX_REACH} times the \
                     problem's box [{l}, {u}]",
                    state.unit
                ),
            ));
        }
    }
    Ok(spec
        .states
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let own = Interval([spec.initial.lower[i], spec.initial.upper[i]]);
            (v.name.to_owned(), given.get(v.name).copied().unwrap_or(own))
        })
        .collect())
}

/// Every state's target for a fixed-target problem, the given ones over the problem's, each
/// inside the box of starts; `None` for a problem whose goals are sampled, which refuses any.
fn check_target(
    problem: &dyn Problem,
    bounds: &BTreeMap<String, Interval>,
    given: Option<&BTreeMap<String, f64>>,
) -> Result<Option<BTreeMap<String, f64>>> {
    let spec = problem.spec();
    let Goal::Fixed { target } = &spec.goal else {
        if given.is_some() {
            return Err(Error::invalid(
                "target",
                format!(
                    "problem {}'s goals are sampled from its goal box, one per trajectory; \
                     it takes no target",
                    problem.name()
                ),
            ));
        }
        return Ok(None);
    };
    let empty = BTreeMap::new();
    let given = given.unwrap_or(&empty);
    for name in given.keys() {
        state_index(problem, "target", name)?;
    }
    let mut full = BTreeMap::new();
    for (v, &own) in spec.states.iter().zip(target) {
        let t = given.get(v.name).copied().unwrap_or(own);
        let Interval([lower, upper]) = bounds[v.name];
        if !(lower <= t && t <= upper) {
            return Err(Error::invalid(
                format!("target.{}", v.name),
                format!("{t} lies outside the bounds [{lower}, {upper}]"),
            ));
        }
        full.insert(v.name.to_owned(), t);
    }
    Ok(Some(full))
}

/// `[lower, upper]` of one state, refused as a whole (`bounds.z`) when it is not two
/// numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval(pub [f64; 2]);

impl Serialize for Interval {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.0.serialize(s)
    }
}

impl<'de> Deserialize<'de> for Interval {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let value = serde_json::Value::deserialize(d)?;
        serde_json::from_value(value.clone())
            .map(Interval)
            .map_err(|_| de::Error::custom(format!("expected [lower, upper], got {value}")))
    }
}

/// An object keyed by the problem's state names (checked against the named problem when the
/// spec is validated, so the document cannot list them: they depend on `problem`).
fn named_schema(description: &str, value: utoipa::openapi::Schema) -> Object {
    ObjectBuilder::new()
        .description(Some(description))
        .additional_properties(Some(AdditionalProperties::RefOr(value.into())))
        .build()
}

fn bounds_schema() -> Object {
    named_schema(
        "Per-state `[lower, upper]` overrides of the problem's box of starts, keyed by its \
         state names (`GET /api/v1/problems`), e.g. `{\"z\": [-3, 3]}`; each within the \
         state's bounds and, where it has none, within 100 times the problem's box.",
        ArrayBuilder::new()
            .items(ObjectBuilder::new().schema_type(Type::Number))
            .min_items(Some(2))
            .max_items(Some(2))
            .into(),
    )
}

fn target_schema() -> Object {
    named_schema(
        "Per-state overrides of a fixed target (the quadcopter's origin), keyed by the \
         problem's state names, e.g. `{\"x\": 1}`; refused for a problem whose goals are \
         sampled.",
        ObjectBuilder::new().schema_type(Type::Number).into(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Body, from_stored, stored};

    fn parse(body: &str) -> Result<DatasetSpec> {
        Body::<DatasetSpec>::parse(body.as_bytes(), &1000).map(|b| b.spec)
    }

    fn field_of(body: &str) -> String {
        match parse(body) {
            Err(Error::Invalid { field, .. }) => field,
            other => panic!("{body}: expected a field error, got {other:?}"),
        }
    }

    #[test]
    fn defaults_fill_a_minimal_spec_and_round_trip() {
        let spec = parse(r#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":1}"#).unwrap();
        let paper = worker::state_space::StateSpace::paper();
        let initial = spec.initial_box().unwrap();
        assert_eq!(
            (initial.lower, initial.upper),
            (paper.lower.to_vec(), paper.upper.to_vec())
        );
        assert_eq!(spec.target().unwrap(), Some(vec![0.0; 5]));
        assert_eq!(spec.problem, "quadcopter");
        assert_eq!(
            (spec.shard_size, spec.job_size(), spec.points()),
            (1000, 8, 59)
        );
        let again: DatasetSpec = from_stored(&stored(&spec).unwrap()).unwrap();
        assert_eq!(again, spec);
    }

    /// Stored specs are looked up by their text (`dataset::find`), so the text of a request
    /// is what the hand-written serialisation before the typed specs stored, byte for byte.
    #[test]
    fn stored_text_is_unchanged_from_earlier_releases() {
        for (body, text) in [
            (
                r#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":1}"#,
                r#"{"bounds":{"theta":[-0.7853981633974483,0.7853981633974483],"vx":[-5.0,5.0],"vz":[-5.0,5.0],"x":[-10.0,10.0],"z":[-10.0,10.0]},"job_size":8,"nodes":30,"objective":"qoc","seed":1,"shard_size":1000,"target":{"theta":0.0,"vx":0.0,"vz":0.0,"x":0.0,"z":0.0},"trajectories":10}"#,
            ),
            (
                r#"{"objective":"toc","trajectories":100,"nodes":5,"seed":7,"bounds":{"x":[-5,5],"theta":[-0.5,0.25]},"target":{"z":1.5,"vx":-0},"shard_size":4}"#,
                r#"{"bounds":{"theta":[-0.5,0.25],"vx":[-5.0,5.0],"vz":[-5.0,5.0],"x":[-5.0,5.0],"z":[-10.0,10.0]},"job_size":4,"nodes":5,"objective":"toc","seed":7,"shard_size":4,"target":{"theta":0.0,"vx":-0.0,"vz":0.0,"x":0.0,"z":1.5},"trajectories":100}"#,
            ),
            (
                r#"{"objective":"qoc","trajectories":64,"nodes":3,"seed":0,"job_size":2,"shard_size":16,"bounds":{"x":[0,0],"vx":[0,0],"z":[0,0],"vz":[0,0],"theta":[0,0]}}"#,
                r#"{"bounds":{"theta":[0.0,0.0],"vx":[0.0,0.0],"vz":[0.0,0.0],"x":[0.0,0.0],"z":[0.0,0.0]},"job_size":2,"nodes":3,"objective":"qoc","seed":0,"shard_size":16,"target":{"theta":0.0,"vx":0.0,"vz":0.0,"x":0.0,"z":0.0},"trajectories":64}"#,
            ),
            (
                r#"{"preset":"paper","objective":"toc"}"#,
                r#"{"bounds":{"theta":[-0.7853981633974483,0.7853981633974483],"vx":[-5.0,5.0],"vz":[-5.0,5.0],"x":[-10.0,10.0],"z":[-10.0,10.0]},"job_size":8,"nodes":30,"objective":"toc","seed":1,"shard_size":1000,"target":{"theta":0.0,"vx":0.0,"vz":0.0,"x":0.0,"z":0.0},"trajectories":200000}"#,
            ),
        ] {
            let spec = Body::<DatasetSpec>::parse(body.as_bytes(), &u64::MAX)
                .unwrap()
                .spec;
            assert_eq!(stored(&spec).unwrap(), text, "{body}");
        }
    }

    #[test]
    fn priority_and_preset_are_read_beside_the_spec_and_not_stored() {
        let body = crate::spec::DatasetRequest::parse(
            br#"{"preset":"demo","objective":"toc","priority":-3}"#,
            &u64::MAX,
        )
        .unwrap();
        assert_eq!((body.priority, body.spec.trajectories), (-3, 400));
        let text = stored(&body.spec).unwrap();
        assert!(
            !text.contains("priority") && !text.contains("preset"),
            "{text}"
        );
        // Recorded `Idempotency-Key`s hold this form, so it must not change either.
        assert_eq!(
            body.canonical().unwrap(),
            format!(r#"{{"priority":-3,"spec":{text}}}"#)
        );
    }

    #[test]
    fn bad_specs_name_their_field() {
        let base = r#""objective":"qoc","trajectories":10,"nodes":30,"seed":1"#;
        for (body, field) in [
            (
                r#"{"trajectories":10,"nodes":30,"seed":1}"#.to_owned(),
                "objective",
            ),
            (
                r#"{"objective":"qoc","nodes":30,"seed":1}"#.to_owned(),
                "trajectories",
            ),
            (
                r#"{"objective":"lqr","trajectories":10,"nodes":30,"seed":1}"#.to_owned(),
                "objective",
            ),
            (
                r#"{"objective":"qoc","trajectories":0,"nodes":30,"seed":1}"#.to_owned(),
                "trajectories",
            ),
            (
                r#"{"objective":"qoc","trajectories":1001,"nodes":30,"seed":1}"#.to_owned(),
                "trajectories",
            ),
            (
                r#"{"objective":"qoc","trajectories":"10","nodes":30,"seed":1}"#.to_owned(),
                "trajectories",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"nodes":2,"seed":1}"#.to_owned(),
                "nodes",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":-1}"#.to_owned(),
                "seed",
            ),
            (format!(r#"{{{base},"bounds":{{"z":[3,-3]}}}}"#), "bounds.z"),
            (format!(r#"{{{base},"bounds":{{"z":[3]}}}}"#), "bounds.z"),
            (
                format!(r#"{{{base},"bounds":{{"vz":["a",1]}}}}"#),
                "bounds.vz",
            ),
            (
                format!(r#"{{{base},"bounds":{{"x":[-1e4,1]}}}}"#),
                "bounds.x",
            ),
            (format!(r#"{{{base},"bounds":{{"q":[0,1]}}}}"#), "bounds.q"),
            (format!(r#"{{{base},"bounds":[1,2]}}"#), "bounds"),
            (format!(r#"{{{base},"target":{{"vx":9}}}}"#), "target.vx"),
            (format!(r#"{{{base},"target":{{"vx":"0"}}}}"#), "target.vx"),
            (format!(r#"{{{base},"shard_size":0}}"#), "shard_size"),
            (format!(r#"{{{base},"job_size":null}}"#), "job_size"),
            (
                format!(r#"{{{base},"shard_size":4,"job_size":5}}"#),
                "job_size",
            ),
            (format!(r#"{{{base},"colour":1}}"#), "colour"),
            (format!(r#"{{{base},"lineage":3}}"#), "lineage"),
            (format!(r#"{{{base},"priority":"soon"}}"#), "priority"),
            (format!(r#"{{{base},"preset":null}}"#), "preset"),
            (format!(r#"{{{base},"preset":"huge"}}"#), "preset"),
            ("[1]".to_owned(), "body"),
            ("{".to_owned(), "body"),
        ] {
            assert_eq!(field_of(&body), field, "{body}");
        }
    }

    #[test]
    fn nodes_default_to_the_objectives() {
        let spec = parse(r#"{"objective":"toc","trajectories":10,"seed":1}"#).unwrap();
        assert_eq!(spec.nodes, 30);
        let spec =
            parse(r#"{"problem":"cartpole","objective":"energy-time","trajectories":10,"seed":1}"#)
                .unwrap();
        let own = worker::problem::by_name("cartpole")
            .unwrap()
            .spec()
            .objectives[0]
            .nodes;
        assert_eq!(spec.nodes, own as u32);
    }

    /// The quadcopter's tasks are the states `StateSpace::sample` has always drawn for a seed
    /// (stored datasets and the reproduction depend on them), with the box overrides.
    #[test]
    fn the_quadcopters_tasks_are_the_state_spaces_samples() {
        let spec = parse(
            r#"{"objective":"qoc","trajectories":50,"seed":9,"bounds":{"z":[-3,3]},"target":{"x":1}}"#,
        )
        .unwrap();
        let mut space = worker::state_space::StateSpace::paper();
        (space.lower[2], space.upper[2]) = (-3.0, 3.0);
        let tasks: Vec<_> = spec.tasks().unwrap().collect();
        let expected = space.sample(9, 50);
        assert_eq!(tasks.len(), 50);
        for (task, x0) in tasks.iter().zip(&expected) {
            assert_eq!(task.x0, x0.to_vec());
            assert_eq!(task.goal, vec![1.0, 0.0, 0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn a_sampled_goal_problem_draws_its_goals_and_stores_its_name() {
        let spec = parse(
            r#"{"problem":"planar-quadrotor","objective":"energy","trajectories":20,"seed":3,"nodes":20}"#,
        )
        .unwrap();
        assert_eq!(spec.target, None);
        assert_eq!(spec.target().unwrap(), None);
        let p = worker::problem::by_name("planar-quadrotor").unwrap();
        let tasks: Vec<_> = spec.tasks().unwrap().collect();
        assert_eq!(tasks, p.spec().sample_tasks(3, 20));
        assert!(tasks.iter().all(|t| p.spec().goal.contains(&t.goal)));
        let text = stored(&spec).unwrap();
        assert!(text.contains(r#""problem":"planar-quadrotor""#), "{text}");
        assert!(!text.contains("target"), "{text}");
        let again: DatasetSpec = from_stored(&text).unwrap();
        assert_eq!(again, spec);
        // The bounds are keyed by the problem's own states.
        let names: Vec<&str> = spec.bounds.keys().map(String::as_str).collect();
        let mut own: Vec<&str> = p.spec().states.iter().map(|v| v.name).collect();
        own.sort_unstable();
        assert_eq!(names, own);
    }

    #[test]
    fn bad_problems_and_their_fields_are_named() {
        let cartpole =
            r#""problem":"cartpole","objective":"energy-time","trajectories":10,"seed":1"#;
        let states: Vec<&str> = worker::problem::by_name("cartpole")
            .unwrap()
            .spec()
            .states
            .iter()
            .map(|v| v.name)
            .collect();
        let first = states[0];
        for (body, field, says) in [
            (
                r#"{"problem":"rocket","objective":"qoc","trajectories":10,"seed":1}"#.to_owned(),
                "problem",
                "quadcopter, cartpole, planar-quadrotor, quadrotor3d",
            ),
            (
                r#"{"problem":null,"objective":"qoc","trajectories":10,"seed":1}"#.to_owned(),
                "problem",
                "",
            ),
            (
                r#"{"problem":"cartpole","objective":"qoc","trajectories":10,"seed":1}"#.to_owned(),
                "objective",
                "energy-time",
            ),
            (
                format!(r#"{{{cartpole},"target":{{}}}}"#),
                "target",
                "sampled",
            ),
            (
                format!(r#"{{{cartpole},"bounds":{{"spin":[0,1]}}}}"#),
                "bounds.spin",
                &states.join(", "),
            ),
            (
                format!(r#"{{{cartpole},"bounds":{{"z":[0,1]}}}}"#),
                "bounds.z",
                "no state",
            ),
            (
                format!(r#"{{{cartpole},"bounds":{{"{first}":[-1e9,1]}}}}"#),
                &format!("bounds.{first}"),
                "beyond",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"seed":1,"target":{"spin":1}}"#.to_owned(),
                "target.spin",
                "x, vx, z, vz, theta",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"seed":1,"bounds":{"theta":[-1,0]}}"#
                    .to_owned(),
                "bounds.theta",
                "state's bounds",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"seed":1,"nodes":null}"#.to_owned(),
                "nodes",
                "",
            ),
            (
                r#"{"objective":"qoc","trajectories":10,"seed":1,"nodes":0}"#.to_owned(),
                "nodes",
                "outside",
            ),
        ] {
            match parse(&body) {
                Err(Error::Invalid { field: got, reason }) => {
                    assert_eq!(got, field, "{body}: {reason}");
                    assert!(reason.contains(says), "{body}: {reason}");
                }
                other => panic!("{body}: expected a field error, got {other:?}"),
            }
        }
    }
}
