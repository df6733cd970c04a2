//! The columns a network learns from and the split of a dataset's trajectories, as the
//! sweep states them and the training report records them (the Parquet reading itself is
//! `trainer::dataset`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use worker::problem::{self, Goal, GoalRange, ProblemSpec};

use crate::error::{Error, Result};
use crate::mlp::NetworkShape;

/// The problem of what was stored before problems were data (model cards, evaluations):
/// the quadcopter's.
pub(crate) fn default_problem() -> String {
    problem::DEFAULT.to_owned()
}

/// Prefix of the columns that hold a trajectory's goal, one per state (`goal_x`), where the
/// problem's goals are sampled (docs/CONTRACTS.md, the shard contract).
pub const GOAL_PREFIX: &str = "goal_";
/// Prefix of the trajectories table's initial-state columns (`x0_x`).
pub const X0_PREFIX: &str = "x0_";

/// The columns a network of one problem learns from, derived from its [`ProblemSpec`]: the
/// input is the state, then the goal (`goal_<state>`) where the problem's goals are sampled,
/// since one network then serves every goal; the output is the controls. With a fixed target
/// the input is the state alone, as for the paper's quadcopter.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Columns {
    /// The problem's registry name.
    pub problem: String,
    /// State names, in the problem's order.
    pub states: Vec<String>,
    /// Control names, in the problem's order.
    pub controls: Vec<String>,
    /// Whether the goal follows the state in the input.
    pub goal_inputs: bool,
    /// The states whose sampled goal is always one value (the cart-pole's velocities: its
    /// goals are at rest), so their goal inputs are constant by design.
    #[serde(default)]
    pub fixed_goals: Vec<usize>,
}

impl Columns {
    pub fn of(spec: &ProblemSpec) -> Self {
        let fixed_goals = match &spec.goal {
            Goal::Fixed { .. } => Vec::new(),
            Goal::Sampled { components } => components
                .iter()
                .enumerate()
                .filter(|(_, c)| match c {
                    GoalRange::Interval { lower, upper } => lower == upper,
                    GoalRange::OneOf { values } => values.len() == 1,
                })
                .map(|(i, _)| i)
                .collect(),
        };
        Self {
            problem: spec.name.to_owned(),
            states: spec.states.iter().map(|v| v.name.to_owned()).collect(),
            controls: spec.controls.iter().map(|v| v.name.to_owned()).collect(),
            goal_inputs: matches!(spec.goal, Goal::Sampled { .. }),
            fixed_goals,
        }
    }

    /// Whether input `c` ([`Columns::inputs`]) is a goal component the problem fixes.
    pub fn is_fixed_input(&self, c: usize) -> bool {
        let nx = self.nx();
        self.goal_inputs && c >= nx && self.fixed_goals.contains(&(c - nx))
    }

    /// The columns of the problem registered as `name`; the error names the field `problem`.
    pub fn for_problem(name: &str) -> Result<Self> {
        let problem =
            problem::by_name(name).map_err(|e| Error::setting("problem", e.to_string()))?;
        Ok(Self::of(problem.spec()))
    }

    /// Number of states, nx.
    pub fn nx(&self) -> usize {
        self.states.len()
    }

    /// The network's input names: the states, then `goal_<state>` where goals are sampled.
    pub fn inputs(&self) -> Vec<String> {
        let goals = self.goal_columns();
        self.states.iter().cloned().chain(goals).collect()
    }

    /// `goal_<state>` per state where goals are sampled, else none.
    pub fn goal_columns(&self) -> Vec<String> {
        if self.goal_inputs {
            self.states
                .iter()
                .map(|s| format!("{GOAL_PREFIX}{s}"))
                .collect()
        } else {
            Vec::new()
        }
    }

    /// `x0_<state>` per state: the trajectories table's initial state.
    pub fn x0_columns(&self) -> Vec<String> {
        self.states
            .iter()
            .map(|s| format!("{X0_PREFIX}{s}"))
            .collect()
    }

    /// The network's output names: the controls.
    pub fn outputs(&self) -> Vec<String> {
        self.controls.clone()
    }

    pub fn shape(&self) -> NetworkShape {
        NetworkShape {
            inputs: self.states.len() * if self.goal_inputs { 2 } else { 1 },
            outputs: self.controls.len(),
        }
    }
}

/// How converged trajectories are divided: `test_fraction` of them are held out, then
/// `validation_fraction` of the rest track training. The default is 80 / 10 / 10 of the
/// whole (validation 1/9 of the rest): the paper holds out 10 % for test and "10 %" for
/// validation, and its count of 9,440,000 training pairs is 160,000 of its 200,000
/// trajectories × 59 points, which pins the validation share to 10 % of the whole rather
/// than 10 % of the training set (that would leave 162,000).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitSpec {
    pub test_fraction: f64,
    pub validation_fraction: f64,
    pub seed: u64,
}

impl Default for SplitSpec {
    fn default() -> Self {
        Self {
            test_fraction: 0.1,
            validation_fraction: 1.0 / 9.0,
            seed: 0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Subset {
    Train,
    Validation,
    Test,
}

#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SubsetSummary {
    pub trajectories: usize,
    pub pairs: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    pub shards: usize,
    /// Trajectory rows in the shards, converged or not.
    pub trajectories: usize,
    pub converged: usize,
    /// Trajectories left out because they did not converge, by status.
    pub excluded: BTreeMap<String, usize>,
    pub train: SubsetSummary,
    pub validation: SubsetSummary,
    pub test: SubsetSummary,
    /// The training trajectories' controls at their last point, the target. Every one of
    /// them is a pair with the same input, so a network fits their mean there, and the paper
    /// ties the distance of the policy's equilibrium from the target to it. `None` in
    /// summaries stored before it was recorded.
    #[serde(default)]
    pub final_control: Option<ControlSpread>,
    /// Per control, the training pairs that set its min–max scaling range: a range follows
    /// its few most extreme samples, so two datasets of one box can scale differently.
    /// Empty in summaries stored before it was recorded.
    #[serde(default)]
    pub target_ranges: Vec<TargetRange>,
}

/// The smallest and largest value of one control over the training pairs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetRange {
    pub min: TargetExtreme,
    pub max: TargetExtreme,
}

/// One training pair at an end of a control's range, and where it comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetExtreme {
    /// The control's value, in its unit.
    pub value: f64,
    pub trajectory_id: i64,
    /// Grid point of the trajectory, from 0 at its initial state.
    pub point: usize,
    /// The network input of that point ([`Columns::inputs`]: the state, then the goal where
    /// goals are sampled).
    pub state: Vec<f64>,
}

impl TargetRange {
    /// The extremes of each control over `pairs`: (trajectory id, point, state, control).
    /// Empty for no pairs.
    pub fn of<'a>(
        pairs: impl Iterator<Item = (i64, usize, &'a [f32], &'a [f32])>,
    ) -> Vec<TargetRange> {
        let mut ranges: Vec<TargetRange> = Vec::new();
        for (trajectory_id, point, state, control) in pairs {
            let extreme = |c: usize| TargetExtreme {
                value: f64::from(control[c]),
                trajectory_id,
                point,
                state: state.iter().map(|v| f64::from(*v)).collect(),
            };
            if ranges.is_empty() {
                ranges = (0..control.len())
                    .map(|c| TargetRange {
                        min: extreme(c),
                        max: extreme(c),
                    })
                    .collect();
                continue;
            }
            for (c, r) in ranges.iter_mut().enumerate() {
                let v = f64::from(control[c]);
                if v < r.min.value {
                    r.min = extreme(c);
                }
                if v > r.max.value {
                    r.max = extreme(c);
                }
            }
        }
        ranges
    }
}

/// Mean and standard deviation of a set of controls, per control in its unit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlSpread {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl ControlSpread {
    /// `None` for no controls; every control vector has the first one's length.
    pub fn of(controls: impl Iterator<Item = Vec<f64>>) -> Option<Self> {
        let (mut n, mut sum, mut sum_sq) = (0usize, Vec::<f64>::new(), Vec::<f64>::new());
        for u in controls {
            if n == 0 {
                sum = vec![0.0; u.len()];
                sum_sq = vec![0.0; u.len()];
            }
            n += 1;
            for (c, v) in u.iter().enumerate() {
                sum[c] += v;
                sum_sq[c] += v * v;
            }
        }
        (n > 0).then(|| {
            let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
            let std = sum_sq
                .iter()
                .zip(&mean)
                .map(|(sq, m)| (sq / n as f64 - m * m).max(0.0).sqrt())
                .collect();
            Self { mean, std }
        })
    }
}

impl DatasetSummary {
    pub fn subset(&self, subset: Subset) -> &SubsetSummary {
        match subset {
            Subset::Train => &self.train,
            Subset::Validation => &self.validation,
            Subset::Test => &self.test,
        }
    }

    pub fn subset_mut(&mut self, subset: Subset) -> &mut SubsetSummary {
        match subset {
            Subset::Train => &mut self.train,
            Subset::Validation => &mut self.validation,
            Subset::Test => &mut self.test,
        }
    }

    pub fn failed(&self) -> usize {
        self.excluded.values().sum()
    }
}

impl SplitSpec {
    pub fn validate(&self) -> Result<()> {
        for (field, value) in [
            ("test_fraction", self.test_fraction),
            ("validation_fraction", self.validation_fraction),
        ] {
            if !(value > 0.0 && value < 1.0) {
                return Err(Error::setting(
                    field,
                    format!("{value} is not strictly between 0 and 1"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_come_from_the_problem() {
        let quadcopter = Columns::for_problem("quadcopter").unwrap();
        assert_eq!(quadcopter.inputs(), ["x", "vx", "z", "vz", "theta"]);
        assert_eq!(quadcopter.outputs(), ["thrust", "pitch_rate"]);
        assert_eq!(quadcopter.x0_columns()[0], "x0_x");
        assert!(quadcopter.goal_columns().is_empty());
        let cartpole = Columns::for_problem("cartpole").unwrap();
        assert_eq!(
            cartpole.inputs()[3..],
            [
                "theta_dot",
                "goal_x",
                "goal_x_dot",
                "goal_theta",
                "goal_theta_dot"
            ]
        );
        assert_eq!(
            cartpole.shape(),
            NetworkShape {
                inputs: 8,
                outputs: 1
            }
        );
        // Its goals are at rest: the velocities' goals are one value.
        assert_eq!(cartpole.fixed_goals, [1, 3]);
        assert!(cartpole.is_fixed_input(5) && !cartpole.is_fixed_input(1));
        let quadrotor = Columns::for_problem("quadrotor3d").unwrap();
        assert_eq!(
            quadrotor.shape(),
            NetworkShape {
                inputs: 24,
                outputs: 4
            }
        );
        let err = Columns::for_problem("pendulum").unwrap_err().to_string();
        assert!(
            err.contains("`problem`") && err.contains("pendulum"),
            "{err}"
        );
    }

    /// A goal component the problem fixes is constant by design and scaled by 1; a state that
    /// happens to be constant is still refused by name.
    #[test]
    fn only_the_problems_fixed_goals_may_be_constant() {
        let cartpole = Columns::for_problem("cartpole").unwrap();
        let rows: Vec<u32> = (0..20).collect();
        let mut inputs = Vec::new();
        let mut targets = Vec::new();
        for r in 0..20 {
            let f = r as f32;
            inputs.extend([
                f,
                0.5 * f,
                0.1 * f,
                -f,
                2.0 - f,
                0.0,
                3.0 * (r % 2) as f32,
                0.0,
            ]);
            targets.push(f.sin());
        }
        let p = crate::preprocessing::fit(&inputs, &targets, &rows, &cartpole).unwrap();
        assert_eq!((p.input_std[5], p.input_mean[5]), (1.0, 0.0));
        assert_eq!(p.scale_input(5, 0.0), 0.0);
        for row in inputs.chunks_exact_mut(8) {
            row[2] = 0.25;
        }
        let err = crate::preprocessing::fit(&inputs, &targets, &rows, &cartpole)
            .unwrap_err()
            .to_string();
        assert!(err.contains("`theta`"), "{err}");
    }
}
