//! The spec of a dataset: M initial states drawn from a seed inside a box, solved for one
//! objective towards a target, in shards and jobs of a size.

use super::Spec;
use crate::{Error, Result};
use serde::de::{self, MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use utoipa::ToSchema;
use utoipa::openapi::schema::{AdditionalProperties, ArrayBuilder, Object, ObjectBuilder, Type};
use worker::dynamics::{NX, State};
use worker::ocp::Objective;
use worker::state_space::{STATE_NAMES, StateSpace};

pub const MAX_NODES: u64 = 500;
pub const MAX_SHARD_SIZE: u64 = 50_000;
pub const MAX_JOB_SIZE: u64 = 1_000;
const DEFAULT_SHARD_SIZE: u64 = 1_000;
/// Each job costs a lease and a submission round trip; 8 trajectories amortise them well
/// (see `coordinator bench-ingest --job-size`) while keeping a lost job cheap to redo.
const DEFAULT_JOB_SIZE: u64 = 8;

/// A dataset as `POST /api/v1/datasets` asks for it (`priority` and `preset` aside) and as it
/// is stored and shown, every default filled in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// `qoc` (quadratic) or `toc` (time-optimal).
    pub objective: Objective,
    /// M, the number of trajectories, 1..=`--max-trajectories`.
    #[schema(minimum = 1)]
    pub trajectories: u64,
    /// K, 3..=500; each trajectory has 2K−1 grid points.
    #[schema(minimum = 3, maximum = 500)]
    pub nodes: u32,
    /// Seed of the initial-state sampler.
    pub seed: u64,
    /// Per-state `[lower, upper]` overrides of the paper's box, e.g. `{"z": [-3, 3]}`.
    #[serde(default = "StateSpace::paper", with = "named_bounds")]
    #[schema(schema_with = bounds_schema)]
    pub bounds: StateSpace,
    /// Per-state target overrides (default the origin), e.g. `{"x": 1}`.
    #[serde(default, with = "named_target")]
    #[schema(schema_with = target_schema)]
    pub target: State,
    /// Trajectories per shard, 1..=50000 (default 1000).
    #[serde(default = "default_shard_size")]
    #[schema(minimum = 1, maximum = 50000)]
    pub shard_size: u64,
    /// Trajectories per job, 1..=1000 and at most `shard_size` (default 8, or `shard_size`
    /// when smaller; always given once validated).
    #[serde(default, deserialize_with = "super::present")]
    #[schema(minimum = 1, maximum = 1000, nullable = false)]
    pub job_size: Option<u64>,
}

fn default_shard_size() -> u64 {
    DEFAULT_SHARD_SIZE
}

impl Spec for DatasetSpec {
    /// `--max-trajectories`.
    type Limits = u64;
    const STORED: u64 = u64::MAX;

    fn preset(name: &str) -> Option<serde_json::Value> {
        crate::preset::dataset(name)
    }

    fn validate(&mut self, &max_trajectories: &u64) -> Result<()> {
        within("trajectories", self.trajectories, 1, max_trajectories)?;
        within("nodes", self.nodes.into(), 3, MAX_NODES)?;
        within("shard_size", self.shard_size, 1, MAX_SHARD_SIZE)?;
        // A job never spans two shards, so a larger one could not be made: refused when
        // asked for, and the default shrinks to a small shard.
        let job_size = self.job_size();
        within("job_size", job_size, 1, MAX_JOB_SIZE.min(self.shard_size))?;
        self.job_size = Some(job_size);
        check_bounds(&self.bounds)?;
        let (bounds, target) = (&self.bounds, &self.target);
        if let Some(i) =
            (0..NX).find(|&i| !(bounds.lower[i] <= target[i] && target[i] <= bounds.upper[i]))
        {
            return Err(Error::invalid(
                format!("target.{}", STATE_NAMES[i]),
                format!(
                    "{} lies outside the bounds [{}, {}]",
                    target[i], bounds.lower[i], bounds.upper[i]
                ),
            ));
        }
        Ok(())
    }
}

impl DatasetSpec {
    pub fn shards(&self) -> u64 {
        self.trajectories.div_ceil(self.shard_size)
    }

    /// Trajectories per job: as asked, or the default for the shard size (a validated spec
    /// always has it filled in).
    pub fn job_size(&self) -> u64 {
        self.job_size
            .unwrap_or(DEFAULT_JOB_SIZE.min(self.shard_size))
    }

    /// Grid points per trajectory, 2K−1.
    pub fn points(&self) -> usize {
        2 * self.nodes as usize - 1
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

fn check_bounds(bounds: &StateSpace) -> Result<()> {
    let theta_max = worker::dynamics::QuadcopterParams::default().theta_max;
    // Far beyond the paper's box (±10 m, ±5 m/s), yet every sample, grid and cost stays a
    // sensible finite number; θ cannot start outside the path constraint |θ| ≤ θmax, or the
    // problem has no feasible point at t = 0.
    let limits = [1e3, 1e2, 1e3, 1e2, theta_max];
    let (lower, upper) = (bounds.lower, bounds.upper);
    for i in 0..NX {
        if lower[i] < -limits[i] || upper[i] > limits[i] {
            return Err(Error::invalid(
                format!("bounds.{}", STATE_NAMES[i]),
                format!(
                    "[{}, {}] reaches beyond ±{}{}",
                    lower[i],
                    upper[i],
                    limits[i],
                    if i == worker::dynamics::idx::THETA {
                        " rad, the pitch limit of the dynamics"
                    } else {
                        ""
                    }
                ),
            ));
        }
    }
    StateSpace::new(lower, upper)?;
    Ok(())
}

/// A state variable named as a key of `bounds` or `target`. Read inside the key, so that
/// an unknown name is reported at its own path (`target.spin`).
struct StateVar(usize);

impl<'de> Deserialize<'de> for StateVar {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        STATE_NAMES
            .iter()
            .position(|n| *n == name)
            .map(StateVar)
            .ok_or_else(|| de::Error::unknown_field(&name, &STATE_NAMES))
    }
}

/// `[lower, upper]` of one variable, refused as a whole (`bounds.z`) when it is not two
/// numbers.
struct Interval([f64; 2]);

impl<'de> Deserialize<'de> for Interval {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let value = serde_json::Value::deserialize(d)?;
        serde_json::from_value(value.clone())
            .map(Interval)
            .map_err(|_| de::Error::custom(format!("expected [lower, upper], got {value}")))
    }
}

/// Reads a map keyed by state variable over `start`, each value set by `set`.
fn named_map<'de, D, V, T>(
    d: D,
    start: T,
    set: fn(&mut T, usize, V),
    expecting: &'static str,
) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
    V: Deserialize<'de>,
{
    struct Named<T, V> {
        start: T,
        set: fn(&mut T, usize, V),
        expecting: &'static str,
    }
    impl<'de, T, V: Deserialize<'de>> Visitor<'de> for Named<T, V> {
        type Value = T;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "{}, keyed by {}", self.expecting, STATE_NAMES.join(", "))
        }
        fn visit_map<A: MapAccess<'de>>(mut self, mut map: A) -> Result<T, A::Error> {
            while let Some(StateVar(i)) = map.next_key()? {
                (self.set)(&mut self.start, i, map.next_value()?);
            }
            Ok(self.start)
        }
    }
    d.deserialize_map(Named {
        start,
        set,
        expecting,
    })
}

/// `bounds` as `{"x": [lower, upper], ...}`, the paper's box where a variable is not given.
mod named_bounds {
    use super::*;

    pub fn serialize<S: Serializer>(b: &StateSpace, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map((0..NX).map(|i| (STATE_NAMES[i], [b.lower[i], b.upper[i]])))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<StateSpace, D::Error> {
        named_map(
            d,
            StateSpace::paper(),
            |b, i, Interval([lower, upper])| {
                b.lower[i] = lower;
                b.upper[i] = upper;
            },
            "an object of [lower, upper]",
        )
    }
}

/// `target` as `{"x": 1, ...}`, 0 where a variable is not given.
mod named_target {
    use super::*;

    pub fn serialize<S: Serializer>(t: &State, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map((0..NX).map(|i| (STATE_NAMES[i], t[i])))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<State, D::Error> {
        named_map(
            d,
            [0.0; NX],
            |t, i, v: f64| t[i] = v,
            "an object of numbers",
        )
    }
}

fn named_schema(description: &str, value: impl Fn() -> utoipa::openapi::Schema) -> Object {
    STATE_NAMES
        .iter()
        .fold(ObjectBuilder::new(), |o, name| o.property(*name, value()))
        .description(Some(description))
        .additional_properties(Some(AdditionalProperties::FreeForm(false)))
        .build()
}

fn bounds_schema() -> Object {
    named_schema(
        "Per-state `[lower, upper]` overrides of the paper's box, e.g. `{\"z\": [-3, 3]}`.",
        || {
            ArrayBuilder::new()
                .items(ObjectBuilder::new().schema_type(Type::Number))
                .min_items(Some(2))
                .max_items(Some(2))
                .into()
        },
    )
}

fn target_schema() -> Object {
    named_schema(
        "Per-state target overrides (default the origin), e.g. `{\"x\": 1}`.",
        || ObjectBuilder::new().schema_type(Type::Number).into(),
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
        assert_eq!(spec.bounds, StateSpace::paper());
        assert_eq!(spec.target, [0.0; NX]);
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
            (format!(r#"{{{base},"priority":"soon"}}"#), "priority"),
            (format!(r#"{{{base},"preset":null}}"#), "preset"),
            (format!(r#"{{{base},"preset":"huge"}}"#), "preset"),
            ("[1]".to_owned(), "body"),
            ("{".to_owned(), "body"),
        ] {
            assert_eq!(field_of(&body), field, "{body}");
        }
    }
}
