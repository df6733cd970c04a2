//! The bodies of the creating `POST`s, typed: each resource's spec is one serde struct that
//! is parsed from the request, validated, stored, documented in the OpenAPI document and
//! read back, so a field is declared once.
//!
//! A body is read in three steps: [`Envelope`] takes out what is not part of the spec
//! (`priority`, which can change later, and `preset`, whose fields the others override);
//! the rest is deserialised with the path of the failing field tracked
//! (serde_path_to_error), so a bad value is a 400 naming it as `grid.units[1]` or
//! `training.batch_size`; then [`Spec::validate`] checks ranges and fields against each
//! other.

pub mod dataset;
pub mod sweep;

pub use dataset::DatasetSpec;
pub use sweep::SweepSpec;

/// The body of `POST /api/v1/datasets`.
pub type DatasetRequest = Body<DatasetSpec>;
/// The body of `POST /api/v1/sweeps`.
pub type SweepRequest = Body<SweepSpec>;

use crate::{Error, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::{Map, Value};
use std::borrow::Cow;
use std::sync::LazyLock;
use utoipa::openapi::{RefOr, Schema};
use utoipa::{PartialSchema, ToSchema};

/// A resource's spec: the creation body's own fields, every default filled in once
/// validated.
pub trait Spec: DeserializeOwned + Serialize + ToSchema {
    /// What a request is checked against besides its own fields (the coordinator's
    /// settings).
    type Limits;
    /// The limits a stored spec is read back under: none, since the settings it was
    /// validated under may have changed since.
    const STORED: Self::Limits;
    /// The names of its presets, for the error that names an unknown one.
    const PRESETS: &'static [&'static str];
    /// The fields of a named preset (`preset.rs`), `None` for an unknown name.
    fn preset(name: &str) -> Option<Value>;
    /// Checks ranges and fields against each other, and fills the defaults that depend on
    /// other fields; the error names the first bad field.
    fn validate(&mut self, limits: &Self::Limits) -> Result<()>;
}

/// What a creating `POST`'s body holds besides the spec; neither is stored with it.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    /// Queue priority, ±1000000 (default 0): higher first, oldest first within a priority.
    #[serde(default)]
    #[schema(minimum = -1000000, maximum = 1000000)]
    pub priority: i64,
    /// A named preset (datasets: `demo`, `paper`, `cartpole-20k`, `planar-quadrotor-20k`,
    /// `quadrotor3d-20k`; sweeps: `demo`, `paper`): its fields, which the others given override.
    #[serde(default, deserialize_with = "present")]
    #[schema(nullable = false)]
    pub preset: Option<String>,
}

impl Envelope {
    /// Its field names, read off its schema so that they are written once.
    fn fields() -> &'static [String] {
        static FIELDS: LazyLock<Vec<String>> = LazyLock::new(|| match Envelope::schema() {
            RefOr::T(Schema::Object(o)) => o.properties.into_keys().collect(),
            _ => Vec::new(),
        });
        &FIELDS
    }
}

/// A parsed creation body: the validated spec and its queue priority. Its schema is the
/// body's: the spec's fields beside the [`Envelope`]'s.
#[derive(Debug)]
pub struct Body<S> {
    pub spec: S,
    pub priority: i64,
}

impl<S: Spec> Body<S> {
    /// Parses and validates a creation body; the error names the first bad field.
    pub fn parse(body: &[u8], limits: &S::Limits) -> Result<Self> {
        let mut fields = object(body)?;
        let envelope: Envelope = typed(
            Envelope::fields()
                .iter()
                .filter_map(|k| fields.remove_entry(k))
                .collect(),
        )?;
        if let Some(name) = &envelope.preset {
            fields = crate::preset::expand(name, S::PRESETS, S::preset, fields)?;
        }
        let priority = check_priority(envelope.priority)?;
        let mut spec: S = typed(fields)?;
        spec.validate(limits)?;
        Ok(Self { spec, priority })
    }

    /// The request in canonical form for `Idempotency-Key` replays: two bodies that differ
    /// only in how they are spelt (defaults left out or given) are the same request.
    pub fn canonical(&self) -> Result<String> {
        Ok(
            serde_json::json!({ "spec": value(&self.spec)?, "priority": self.priority })
                .to_string(),
        )
    }
}

/// The body's schema, named for the spec with `Spec` replaced by `Request`
/// (`DatasetRequest`): the spec's object with the envelope's properties added.
impl<S: ToSchema> PartialSchema for Body<S> {
    fn schema() -> RefOr<Schema> {
        match (S::schema(), Envelope::schema()) {
            (RefOr::T(Schema::Object(mut body)), RefOr::T(Schema::Object(envelope))) => {
                body.properties.extend(envelope.properties);
                body.description = Some(format!(
                    "A `{}` with `priority` and `preset`, which are not stored with it.",
                    S::name()
                ));
                RefOr::T(Schema::Object(body))
            }
            // Every spec is a struct with named fields, whose schema is an object.
            (spec, _) => spec,
        }
    }
}

impl<S: ToSchema> ToSchema for Body<S> {
    fn name() -> Cow<'static, str> {
        Cow::Owned(format!("{}Request", S::name().trim_end_matches("Spec")))
    }

    fn schemas(schemas: &mut Vec<(String, RefOr<Schema>)>) {
        S::schemas(schemas);
    }
}

/// The stored text of a spec. `serde_json::Value` keeps its keys sorted, and stored specs
/// have always been that serialisation: `dataset::find` and `sweep::find` look a spec up by
/// its text, so the text of the same request must never change.
pub fn stored<S: Spec>(spec: &S) -> Result<String> {
    Ok(value(spec)?.to_string())
}

/// Reads a spec stored by [`stored`]; it was validated then, so any error is corruption.
pub fn from_stored<S: Spec>(text: &str) -> Result<S> {
    object(text.as_bytes())
        .and_then(typed::<S>)
        .and_then(|mut spec| spec.validate(&S::STORED).map(|()| spec))
        .map_err(|e| Error::Internal(format!("stored {} is unreadable: {e}", S::name())))
}

fn value<S: Serialize>(spec: &S) -> Result<Value> {
    serde_json::to_value(spec).map_err(|e| Error::Internal(e.to_string()))
}

/// A JSON body as an object: one that is not JSON, or not an object, is refused naming
/// `body`. Parsed whole first, so a syntax error anywhere is always `body`, never the
/// field it happened to be read in.
pub fn object(body: &[u8]) -> Result<Map<String, Value>> {
    match serde_json::from_slice(body) {
        Ok(Value::Object(fields)) => Ok(fields),
        Ok(_) => Err(Error::invalid("body", "expected a JSON object")),
        Err(e) => Err(Error::invalid("body", format!("not valid JSON: {e}"))),
    }
}

/// Deserialises `T` from a JSON object; the error names the field at fault by its path.
pub fn typed<T: DeserializeOwned>(fields: Map<String, Value>) -> Result<T> {
    serde_path_to_error::deserialize(Value::Object(fields)).map_err(|e| {
        let path = match e.path().to_string() {
            root if root == "." => String::new(),
            path => path,
        };
        let reason = e.into_inner().to_string();
        // serde reports a missing field at the object that lacks it; name the field itself.
        let missing = reason
            .strip_prefix("missing field `")
            .and_then(|rest| rest.split('`').next());
        let field = match (path.is_empty(), missing) {
            (true, None) => "body".to_owned(),
            (true, Some(name)) => name.to_owned(),
            (false, None) => path,
            (false, Some(name)) => format!("{path}.{name}"),
        };
        Error::invalid(field, reason)
    })
}

/// For an optional field that may be left out but not sent as `null`.
fn present<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// `{"priority": n}` of the priority routes and of creation bodies.
pub const MAX_PRIORITY: i64 = 1_000_000;

pub fn check_priority(n: i64) -> crate::Result<i64> {
    if !(-MAX_PRIORITY..=MAX_PRIORITY).contains(&n) {
        return Err(Error::invalid(
            "priority",
            format!("{n} is outside -{MAX_PRIORITY}..={MAX_PRIORITY}"),
        ));
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Probe {
        a: u32,
        nested: Vec<Inner>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        b: u32,
    }

    fn field_of(body: &str) -> String {
        match object(body.as_bytes()).and_then(typed::<Probe>) {
            Err(Error::Invalid { field, .. }) => field,
            other => panic!("{body}: {other:?}"),
        }
    }

    #[test]
    fn errors_name_the_field_by_its_path() {
        let probe: Probe = typed(object(br#"{"a":1,"nested":[{"b":2}]}"#).unwrap()).unwrap();
        assert_eq!((probe.a, probe.nested[0].b), (1, 2));
        assert_eq!(field_of(r#"{"nested":[]}"#), "a");
        assert_eq!(field_of(r#"{"a":-1,"nested":[]}"#), "a");
        assert_eq!(
            field_of(r#"{"a":1,"nested":[{"b":1},{"b":"x"}]}"#),
            "nested[1].b"
        );
        assert_eq!(field_of(r#"{"a":1,"nested":[{}]}"#), "nested[0].b");
        assert_eq!(
            field_of(r#"{"a":1,"nested":[{"b":1,"c":2}]}"#),
            "nested[0].c"
        );
        assert_eq!(field_of(r#"{"a":1,"nested":[],"z":0}"#), "z");
        assert_eq!(field_of("[1]"), "body");
        assert_eq!(field_of("{"), "body");
    }
}
