//! The columns a network learns from and the split of a dataset's trajectories, as the
//! sweep states them and the training report records them (the Parquet reading itself is
//! `trainer::dataset`).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use worker::problem::{self, Goal, ProblemSpec};

use crate::error::{Error, Result};
use crate::mlp::NetworkShape;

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
}

impl Columns {
    pub fn of(spec: &ProblemSpec) -> Self {
        Self {
            problem: spec.name.to_owned(),
            states: spec.states.iter().map(|v| v.name.to_owned()).collect(),
            controls: spec.controls.iter().map(|v| v.name.to_owned()).collect(),
            goal_inputs: matches!(spec.goal, Goal::Sampled { .. }),
        }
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
