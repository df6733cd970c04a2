//! Named presets for datasets and sweeps: `demo` (small enough to run end to end on a
//! laptop in minutes) and `paper` (Tailor & Izzo's setup: M = 200,000 per objective, K = 30,
//! units {50, 100, 200, 500, 1000} × layers 1..10 × {ReLU, softplus}, their training
//! settings). A request names one with `"preset"`; its other fields override the preset's.

use crate::{Error, Result};
use serde_json::{Map, Value, json};

pub const NAMES: [&str; 2] = ["demo", "paper"];

fn dataset(name: &str) -> Option<Value> {
    Some(match name {
        // Hundreds of trajectories: enough for the networks to beat a constant predictor
        // clearly and for Algorithm 1 to have test trajectories, in seconds per dataset.
        "demo" => json!({"trajectories": 400, "nodes": 30, "seed": 1}),
        "paper" => json!({"trajectories": 200_000, "nodes": 30, "seed": 1}),
        _ => return None,
    })
}

fn sweep(name: &str) -> Option<Value> {
    Some(match name {
        "demo" => json!({
            "name": "demo",
            "grid": {"units": [32, 64], "layers": [1, 2], "activations": ["relu", "softplus"]},
            "training": {"max_epochs": 60},
            "evaluation": {"trajectories": 20, "horizon_s": 20},
        }),
        "paper" => json!({
            "name": "paper",
            "grid": {
                "units": [50, 100, 200, 500, 1000],
                "layers": [1, 2, 3, 4, 5, 6, 7, 8, 9, 10],
                "activations": ["relu", "softplus"],
            },
            "training": {"max_epochs": 1000},
            "evaluation": {"trajectories": 100},
        }),
        _ => return None,
    })
}

/// Merges `override_` into `base`, recursing into objects.
fn merge(base: &mut Map<String, Value>, override_: Map<String, Value>) {
    for (k, v) in override_ {
        match (base.get_mut(&k), v) {
            (Some(Value::Object(b)), Value::Object(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Expands a `"preset"` in a request body, or returns the body unchanged without one.
fn expand(body: &[u8], preset: fn(&str) -> Option<Value>) -> Result<Vec<u8>> {
    let Ok(Value::Object(mut fields)) = serde_json::from_slice::<Value>(body) else {
        // Malformed bodies are left to the spec parser, which names the problem.
        return Ok(body.to_vec());
    };
    let Some(name) = fields.remove("preset") else {
        return Ok(body.to_vec());
    };
    let name = name
        .as_str()
        .ok_or_else(|| Error::invalid("preset", "expected a string"))?;
    let Some(Value::Object(mut base)) = preset(name) else {
        return Err(Error::invalid(
            "preset",
            format!("{name:?} is not one of {}", NAMES.join(", ")),
        ));
    };
    merge(&mut base, fields);
    Ok(Value::Object(base).to_string().into_bytes())
}

pub fn expand_dataset(body: &[u8]) -> Result<Vec<u8>> {
    expand(body, dataset)
}

pub fn expand_sweep(body: &[u8]) -> Result<Vec<u8>> {
    expand(body, sweep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::DatasetSpec;
    use crate::sweep::SweepSpec;

    #[test]
    fn presets_expand_to_valid_specs_and_fields_override_them() {
        for name in NAMES {
            let body =
                expand_dataset(format!(r#"{{"preset":"{name}","objective":"toc"}}"#).as_bytes())
                    .unwrap();
            let spec = DatasetSpec::from_json(&body, u64::MAX).unwrap();
            assert_eq!(spec.nodes, 30);
            let body =
                expand_sweep(format!(r#"{{"preset":"{name}","datasets":[1,2]}}"#).as_bytes())
                    .unwrap();
            SweepSpec::from_json(&body).unwrap();
        }
        let paper = expand_sweep(br#"{"preset":"paper","datasets":[1,2]}"#).unwrap();
        let paper = SweepSpec::from_json(&paper).unwrap();
        assert_eq!(
            paper.cells().len(),
            2 * 5 * 10 * 2,
            "the paper's grid, per objective"
        );
        let body =
            expand_dataset(br#"{"preset":"paper","objective":"qoc","trajectories":7}"#).unwrap();
        assert_eq!(
            DatasetSpec::from_json(&body, u64::MAX)
                .unwrap()
                .trajectories,
            7
        );
        let body =
            expand_sweep(br#"{"preset":"demo","datasets":[1],"grid":{"units":[8]}}"#).unwrap();
        let spec = SweepSpec::from_json(&body).unwrap();
        assert_eq!(spec.grid.units, vec![8]);
        assert_eq!(
            spec.grid.layers,
            vec![1, 2],
            "nested fields merge, not replace"
        );
    }

    #[test]
    fn an_unknown_preset_names_the_field() {
        match expand_dataset(br#"{"preset":"huge","objective":"qoc"}"#) {
            Err(Error::Invalid { field, .. }) => assert_eq!(field, "preset"),
            other => panic!("{other:?}"),
        }
        match expand_sweep(br#"{"preset":3}"#) {
            Err(Error::Invalid { field, .. }) => assert_eq!(field, "preset"),
            other => panic!("{other:?}"),
        }
    }
}
