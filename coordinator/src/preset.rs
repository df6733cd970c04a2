//! Named presets for datasets and sweeps: `demo` (small enough to run end to end on a
//! laptop in minutes) and `paper` (Tailor & Izzo's setup: M = 200,000 per objective, K = 30,
//! units {50, 100, 200, 500, 1000} × layers 1..10 × {ReLU, softplus}, their training
//! settings), both of the quadcopter; and for each of GCImOpt's problems a dataset of
//! 20,000 trajectories of its objective at its own K (`cartpole-20k`, `planar-quadrotor-20k`,
//! `quadrotor3d-20k`, issue 25). A request names one with `"preset"`; its other fields
//! override the preset's.

use crate::{Error, Result};
use serde_json::{Map, Value, json};

pub const DATASETS: [&str; 5] = [
    "demo",
    "paper",
    "cartpole-20k",
    "planar-quadrotor-20k",
    "quadrotor3d-20k",
];
pub const SWEEPS: [&str; 2] = ["demo", "paper"];

/// The fields of the named dataset preset.
pub fn dataset(name: &str) -> Option<Value> {
    let twenty_thousand = |problem: &str, objective: &str| json!({"problem": problem, "objective": objective, "trajectories": 20_000, "seed": 1});
    Some(match name {
        // Hundreds of trajectories: enough for the networks to beat a constant predictor
        // clearly and for Algorithm 1 to have test trajectories, in seconds per dataset.
        // K is the objective's (the quadcopter's 30), so the demo serves any problem.
        "demo" => json!({"trajectories": 400, "seed": 1}),
        "paper" => json!({"trajectories": 200_000, "nodes": 30, "seed": 1}),
        "cartpole-20k" => twenty_thousand("cartpole", "energy-time"),
        "planar-quadrotor-20k" => twenty_thousand("planar-quadrotor", "energy"),
        "quadrotor3d-20k" => twenty_thousand("quadrotor3d", "energy"),
        _ => return None,
    })
}

/// The fields of the named sweep preset.
pub fn sweep(name: &str) -> Option<Value> {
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
            // Keras's `ReduceLROnPlateau` default `min_delta`, which the paper's training ran
            // with (docs/ARCHITECTURE.md, "Plateau schedule").
            "training": {"max_epochs": 1000, "plateau_min_delta": 1e-4},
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

/// The named preset's fields with `fields` merged over them.
pub fn expand(
    name: &str,
    names: &[&str],
    preset: fn(&str) -> Option<Value>,
    fields: Map<String, Value>,
) -> Result<Map<String, Value>> {
    let Some(Value::Object(mut base)) = preset(name) else {
        return Err(Error::invalid(
            "preset",
            format!("{name:?} is not one of {}", names.join(", ")),
        ));
    };
    merge(&mut base, fields);
    Ok(base)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Body, DatasetSpec, SweepSpec};

    fn dataset(body: &str) -> crate::Result<DatasetSpec> {
        Body::parse(body.as_bytes(), &u64::MAX).map(|b| b.spec)
    }

    fn sweep(body: &str) -> crate::Result<SweepSpec> {
        Body::parse(body.as_bytes(), &u64::MAX).map(|b| b.spec)
    }

    #[test]
    fn presets_expand_to_valid_specs_and_fields_override_them() {
        for name in SWEEPS {
            let spec = dataset(&format!(r#"{{"preset":"{name}","objective":"toc"}}"#)).unwrap();
            assert_eq!(spec.nodes, 30);
            sweep(&format!(r#"{{"preset":"{name}","datasets":[1,2]}}"#)).unwrap();
        }
        // Each of GCImOpt's problems has its 20,000-trajectory dataset, alone a whole request.
        for name in &DATASETS[2..] {
            let spec = dataset(&format!(r#"{{"preset":"{name}"}}"#)).unwrap();
            assert_eq!(format!("{}-20k", spec.problem), *name);
            assert_eq!(spec.trajectories, 20_000);
            assert_eq!(spec.nodes, spec.objective().unwrap().nodes as u32);
        }
        let names: Vec<&str> = DATASETS[2..]
            .iter()
            .map(|n| n.trim_end_matches("-20k"))
            .collect();
        let others: Vec<&str> = worker::problem::registry()
            .map(|p| p.name())
            .filter(|n| *n != worker::problem::DEFAULT)
            .collect();
        assert_eq!(names, others, "one preset per new problem");
        let paper = sweep(r#"{"preset":"paper","datasets":[1,2]}"#).unwrap();
        assert_eq!(
            paper.cells().len(),
            2 * 5 * 10 * 2,
            "the paper's grid, per objective"
        );
        let spec = dataset(r#"{"preset":"paper","objective":"qoc","trajectories":7}"#).unwrap();
        assert_eq!(spec.trajectories, 7);
        let spec = sweep(r#"{"preset":"demo","datasets":[1],"grid":{"units":[8]}}"#).unwrap();
        assert_eq!(spec.grid.units, vec![8]);
        assert_eq!(
            spec.grid.layers,
            vec![1, 2],
            "nested fields merge, not replace"
        );
    }

    #[test]
    fn an_unknown_preset_names_the_field() {
        for result in [
            dataset(r#"{"preset":"huge","objective":"qoc"}"#).map(drop),
            sweep(r#"{"preset":3}"#).map(drop),
        ] {
            match result {
                Err(Error::Invalid { field, .. }) => assert_eq!(field, "preset"),
                other => panic!("{other:?}"),
            }
        }
    }
}
