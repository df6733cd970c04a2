//! GCImOpt's input features for goal-conditioned networks, as the model card records them: a
//! map from the network's raw input (the state, then the goal) to what the network sees. The
//! problem declares which states are positions and angles
//! ([`worker::problem::Problem::input_features`]); this is that declaration written out with
//! the feature names, so that the exported policy (or any reader of `model.json`) applies the
//! same map at inference.

use serde::{Deserialize, Serialize};

use crate::dataset::Columns;
use crate::error::{Error, Result};

/// The features, in order: `goal − state` for each position; the state's other non-angle
/// components; `sin`, `cos` of the state's angles; the goal's other non-angle components;
/// `sin`, `cos` of the goal's angles. The goal's positions enter only through the difference,
/// so a policy is the same wherever its task lies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureMap {
    /// Number of states; the raw input is twice as long (state, then goal).
    pub states: usize,
    /// State indices fed as `goal − state`.
    pub goal_relative: Vec<usize>,
    /// State indices fed as `sin`, `cos` (of the state's and of the goal's).
    pub angles: Vec<usize>,
    /// One name per feature, in order (for readers of the card; checked against the map).
    pub names: Vec<String>,
}

impl FeatureMap {
    /// The features `columns`' problem declares; refused (naming the field `features`) where
    /// it declares none or its network takes no goal.
    pub fn for_columns(columns: &Columns) -> Result<Self> {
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
        let mut map = Self {
            states: columns.nx(),
            goal_relative: declared.goal_relative.to_vec(),
            angles: declared.angles.to_vec(),
            names: Vec::new(),
        };
        map.names = map.derive_names(&columns.states);
        map.validate()?;
        Ok(map)
    }

    /// States that are neither positions nor angles, in order.
    fn plain(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.states).filter(|i| !self.goal_relative.contains(i) && !self.angles.contains(i))
    }

    fn derive_names(&self, states: &[String]) -> Vec<String> {
        let mut names: Vec<String> = self
            .goal_relative
            .iter()
            .map(|&p| format!("goal_minus_{}", states[p]))
            .collect();
        for prefix in ["", "goal_"] {
            names.extend(self.plain().map(|i| format!("{prefix}{}", states[i])));
            for &a in &self.angles {
                names.push(format!("sin_{prefix}{}", states[a]));
                names.push(format!("cos_{prefix}{}", states[a]));
            }
        }
        names
    }

    /// Number of features.
    pub fn width(&self) -> usize {
        self.goal_relative.len()
            + 2 * (self.states - self.goal_relative.len())
            + 2 * self.angles.len()
    }

    /// Length of the raw input: the state, then the goal.
    pub fn raw_width(&self) -> usize {
        2 * self.states
    }

    /// Indices in range and disjoint, and one name per feature (a card edited by hand or
    /// written by another version is refused here rather than misread).
    pub fn validate(&self) -> Result<()> {
        let mut seen = vec![false; self.states];
        for &i in self.goal_relative.iter().chain(&self.angles) {
            if i >= self.states || std::mem::replace(&mut seen[i], true) {
                return Err(Error::setting(
                    "features",
                    format!(
                        "state index {i} is out of range of {} states or listed twice",
                        self.states
                    ),
                ));
            }
        }
        if self.names.len() != self.width() {
            return Err(Error::setting(
                "features.names",
                format!("{} names for {} features", self.names.len(), self.width()),
            ));
        }
        Ok(())
    }

    /// Writes the features of `raw` (state, then goal: [`FeatureMap::raw_width`] values) into
    /// `out` ([`FeatureMap::width`] values).
    pub fn apply(&self, raw: &[f64], out: &mut [f64]) {
        let (x, goal) = raw[..self.raw_width()].split_at(self.states);
        let mut k = 0;
        let mut put = |v: f64| {
            out[k] = v;
            k += 1;
        };
        for &p in &self.goal_relative {
            put(goal[p] - x[p]);
        }
        for part in [x, goal] {
            for i in self.plain() {
                put(part[i]);
            }
            for &a in &self.angles {
                let (sin, cos) = part[a].sin_cos();
                put(sin);
                put(cos);
            }
        }
    }

    /// Per feature, whether it is computed from goal components alone that `columns`' problem
    /// fixes (the cart-pole's goal velocities): such a feature may be constant over a dataset
    /// that is not relabelled, and is then centred rather than refused.
    pub fn fixed(&self, columns: &Columns) -> Vec<bool> {
        let fixed_goal = |i: usize| columns.fixed_goals.contains(&i);
        let mut out = vec![false; self.goal_relative.len()];
        out.extend(self.plain().map(|_| false));
        out.extend(self.angles.iter().flat_map(|_| [false, false]));
        out.extend(self.plain().map(&fixed_goal));
        out.extend(self.angles.iter().flat_map(|&a| [fixed_goal(a); 2]));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planar() -> (Columns, FeatureMap) {
        let columns = Columns::for_problem("planar-quadrotor").unwrap();
        let map = FeatureMap::for_columns(&columns).unwrap();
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
        let fixed = map.fixed(&columns);
        assert_eq!(fixed.iter().filter(|f| **f).count(), 5);
        assert!(fixed[7..].iter().all(|f| *f));
    }

    #[test]
    fn fixed_goal_features_follow_the_problem_and_bad_maps_are_refused() {
        let cartpole = Columns::for_problem("cartpole").unwrap();
        let map = FeatureMap::for_columns(&cartpole).unwrap();
        // x rel; ẋ, θ̇; sin θ, cos θ; goal ẋ, goal θ̇ (fixed at 0); sin, cos goal θ (0 or π).
        assert_eq!(
            map.fixed(&cartpole),
            [false, false, false, false, false, true, true, false, false]
        );
        let quadcopter = Columns::for_problem("quadcopter").unwrap();
        let err = FeatureMap::for_columns(&quadcopter)
            .unwrap_err()
            .to_string();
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
