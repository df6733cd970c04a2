//! GCImOpt's input features for goal-conditioned networks, as the model card records them: a
//! map from the network's raw input (the state, then the goal) to what the network sees. The
//! problem declares which states are positions and angles
//! ([`crate::problem::Problem::input_features`]); `fleet_types::features::for_columns` writes
//! that declaration out with the feature names, and the law applies the map at inference.

use serde::{Deserialize, Serialize};

use crate::WorkerError;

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
    /// States that are neither positions nor angles, in order.
    pub fn plain(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.states).filter(|i| !self.goal_relative.contains(i) && !self.angles.contains(i))
    }

    /// One name per feature, from the state names.
    pub fn derive_names(&self, states: &[String]) -> Vec<String> {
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
    pub fn validate(&self) -> Result<(), WorkerError> {
        let mut seen = vec![false; self.states];
        for &i in self.goal_relative.iter().chain(&self.angles) {
            if i >= self.states || std::mem::replace(&mut seen[i], true) {
                return Err(WorkerError::invalid(
                    "features",
                    format!(
                        "state index {i} is out of range of {} states or listed twice",
                        self.states
                    ),
                ));
            }
        }
        if self.names.len() != self.width() {
            return Err(WorkerError::invalid(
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
}
