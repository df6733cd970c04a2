//! GCImOpt's input features for goal-conditioned networks, written out for one problem's
//! columns: the problem declares which states are positions and angles
//! ([`worker::problem::Problem::input_features`]); this is that declaration with the feature
//! names, so that the exported policy (or any reader of `model.json`) applies the same map at
//! inference. The map itself and how it applies are the worker's ([`FeatureMap`]).

pub use worker::policy::FeatureMap;

use crate::dataset::Columns;
use crate::error::{Error, Result};

/// The features `columns`' problem declares; refused (naming the field `features`) where
/// it declares none or its network takes no goal.
pub fn for_columns(columns: &Columns) -> Result<FeatureMap> {
    let problem = worker::problem::by_name(&columns.problem)
        .map_err(|e| Error::setting("problem", e.to_string()))?;
    let declared = problem.input_features().ok_or_else(|| {
        Error::setting(
            "features",
            format!("problem {:?} declares no input features", columns.problem),
        )
    })?;
    if !columns.goal_inputs {
        return Err(Error::setting(
            "features",
            format!(
                "problem {:?} has a fixed target, so its network takes no goal to be relative to",
                columns.problem
            ),
        ));
    }
    let mut map = FeatureMap {
        states: columns.nx(),
        goal_relative: declared.goal_relative.to_vec(),
        angles: declared.angles.to_vec(),
        names: Vec::new(),
    };
    map.names = map.derive_names(&columns.states);
    map.validate()?;
    Ok(map)
}

/// Per feature, whether it is computed from goal components alone that `columns`' problem
/// fixes (the cart-pole's goal velocities): such a feature may be constant over a dataset
/// that is not relabelled, and is then centred rather than refused.
pub fn fixed(map: &FeatureMap, columns: &Columns) -> Vec<bool> {
    let fixed_goal = |i: usize| columns.fixed_goals.contains(&i);
    let mut out = vec![false; map.goal_relative.len()];
    out.extend(map.plain().map(|_| false));
    out.extend(map.angles.iter().flat_map(|_| [false, false]));
    out.extend(map.plain().map(&fixed_goal));
    out.extend(map.angles.iter().flat_map(|&a| [fixed_goal(a); 2]));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planar() -> (Columns, FeatureMap) {
        let columns = Columns::for_problem("planar-quadrotor").unwrap();
        let map = for_columns(&columns).unwrap();
        (columns, map)
    }

    #[test]
    fn planar_quadrotor_features_are_gcimopts() {
        let (columns, map) = planar();
        assert_eq!(map.width(), 12);
        assert_eq!(
            map.names,
            [
                "goal_minus_x",
                "goal_minus_z",
                "x_dot",
                "z_dot",
                "theta_dot",
                "sin_theta",
                "cos_theta",
                "goal_x_dot",
                "goal_z_dot",
                "goal_theta_dot",
                "sin_goal_theta",
                "cos_goal_theta"
            ]
        );
        // x, ẋ, z, ż, θ, θ̇ then the goal's.
        let raw = [
            1.0, 0.5, -2.0, 0.25, 0.3, -0.7, 4.0, 0.0, 1.0, 0.0, 0.0, 0.0,
        ];
        let mut out = vec![0.0; map.width()];
        map.apply(&raw, &mut out);
        let expected = [
            3.0,
            3.0,
            0.5,
            0.25,
            -0.7,
            0.3f64.sin(),
            0.3f64.cos(),
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        assert_eq!(out, expected);
        // The task moved by a common offset gives the same features.
        let mut shifted = raw;
        for i in [0, 2, 6, 8] {
            shifted[i] += 7.5;
        }
        let mut moved = vec![0.0; map.width()];
        map.apply(&shifted, &mut moved);
        assert_eq!(moved, out);
        // Its goals hover: every goal component but the position is fixed at 0.
        let fixed = fixed(&map, &columns);
        assert_eq!(fixed.iter().filter(|f| **f).count(), 5);
        assert!(fixed[7..].iter().all(|f| *f));
    }

    #[test]
    fn fixed_goal_features_follow_the_problem_and_bad_maps_are_refused() {
        let cartpole = Columns::for_problem("cartpole").unwrap();
        let map = for_columns(&cartpole).unwrap();
        // x rel; ẋ, θ̇; sin θ, cos θ; goal ẋ, goal θ̇ (fixed at 0); sin, cos goal θ (0 or π).
        assert_eq!(
            fixed(&map, &cartpole),
            [false, false, false, false, false, true, true, false, false]
        );
        let quadcopter = Columns::for_problem("quadcopter").unwrap();
        let err = for_columns(&quadcopter).unwrap_err().to_string();
        assert!(err.contains("`features`"), "{err}");
        let (_, mut bad) = planar();
        bad.angles.push(0);
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("listed twice"), "{err}");
        let (_, mut short) = planar();
        short.names.pop();
        assert!(short.validate().is_err());
    }
}
