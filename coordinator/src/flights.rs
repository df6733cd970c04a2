//! A trained cell's policy flown from a chosen initial state (and, where the problem's goals
//! are sampled, a chosen goal) next to the optimal trajectory between them, for the
//! dashboard's flight page. Any registered problem: its dynamics, control bounds and
//! objective come from `worker::problem`.

use crate::store::Db;
use crate::{Error, Result};
use fleet_types::evaluation::flight::{FlightSettings, Plant, fly};
use fleet_types::evaluation::law::NetworkLaw;
use serde::Serialize;
use std::path::Path;
use worker::ocp::{self, OcpSettings};
use worker::problem::Goal;

/// Samples per second of the flown policy.
const FLIGHT_SAMPLES_PER_S: f64 = 100.0;

#[derive(Debug, Serialize)]
pub struct Trajectory {
    pub t: Vec<f64>,
    /// The problem's nx states per sample.
    pub x: Vec<Vec<f64>>,
    /// Its nu controls per sample.
    pub u: Vec<Vec<f64>>,
}

#[derive(Debug, Serialize)]
pub struct Flights {
    pub problem: String,
    pub x0: Vec<f64>,
    /// The goal flown to: the problem's fixed target, or the one asked for.
    pub target: Vec<f64>,
    pub objective: String,
    /// The policy flown (clipped controls, Dopri5 at rtol 1e-8) for the optimal trajectory's
    /// final time, or 10 s when the optimiser failed.
    pub policy: Trajectory,
    /// J of the objective along the policy's flight.
    pub policy_cost: f64,
    pub optimal: Option<Trajectory>,
    pub optimal_cost: Option<f64>,
    pub optimal_status: String,
}

/// A state as the query gives it (`field` is `x0` or `goal`): comma-separated numbers, each
/// finite and below 1e3 in magnitude; its length is checked against the problem later.
pub fn parse_state(raw: Option<&str>, field: &'static str) -> Result<Vec<f64>> {
    let raw = raw.ok_or_else(|| {
        Error::invalid(field, "missing: give one value per state, comma-separated")
    })?;
    let values: Vec<f64> = raw
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::invalid(field, format!("{raw:?}: {e}")))?;
    if values.iter().any(|v| !v.is_finite() || v.abs() > 1e3) {
        return Err(Error::invalid(
            field,
            "every value must be finite and below 1e3 in magnitude",
        ));
    }
    Ok(values)
}

/// What a flight is of: the dataset's problem, objective, fixed target (empty where goals are
/// sampled) and nodes.
pub struct FlightTask {
    pub problem: String,
    pub objective: String,
    pub target: Vec<f64>,
    pub nodes: usize,
}

pub async fn fly_cell(
    db: &Db,
    data_dir: &Path,
    specs: &crate::Coordinator,
    sweep_id: i64,
    cell: i64,
    x0: Vec<f64>,
    goal: Option<Vec<f64>>,
) -> Result<Flights> {
    let dataset_id: Option<i64> =
        sqlx::query_scalar("SELECT dataset_id FROM cells WHERE sweep_id = ? AND idx = ?")
            .bind(sweep_id)
            .bind(cell)
            .fetch_optional(&db.read)
            .await?;
    let dataset_id =
        dataset_id.ok_or_else(|| Error::NotFound(format!("cell {cell} of sweep {sweep_id}")))?;
    // Checks the cell is trained and its files exist.
    crate::sweep::model_file(db, data_dir, sweep_id, cell, fleet_types::model::CARD_FILE).await?;
    let spec = specs.spec(dataset_id).await?;
    let task = FlightTask {
        problem: spec.problem.clone(),
        objective: spec.objective.clone(),
        target: spec.target()?.unwrap_or_default(),
        nodes: spec.nodes as usize,
    };
    let dir = crate::paths::model_dir(data_dir, sweep_id, cell);
    tokio::task::spawn_blocking(move || fly_model(&dir, &task, x0, goal))
        .await
        .map_err(|e| Error::Internal(format!("flight task: {e}")))?
}

/// The model in `dir` flown for `task` from `x0` to `goal` (required where the problem's goals
/// are sampled, refused where its target is fixed), beside the optimum between them.
pub fn fly_model(
    dir: &Path,
    task: &FlightTask,
    x0: Vec<f64>,
    goal: Option<Vec<f64>>,
) -> Result<Flights> {
    let settings = OcpSettings {
        nodes: task.nodes,
        ..OcpSettings::default()
    };
    let problem = worker::problem::by_name(&task.problem)
        .map_err(|e| Error::Internal(format!("the dataset's problem: {e}")))?;
    let objective = problem
        .spec()
        .objective(&task.objective)
        .map_err(|e| Error::Internal(format!("the dataset's objective: {e}")))?;
    let nx = problem.nx();
    if x0.len() != nx {
        return Err(Error::invalid(
            "x0",
            format!(
                "{} values, not problem {:?}'s {nx} ({})",
                x0.len(),
                problem.name(),
                state_names(problem)
            ),
        ));
    }
    let goal = match (&problem.spec().goal, goal) {
        (Goal::Fixed { .. }, None) => task.target.clone(),
        (Goal::Fixed { .. }, Some(_)) => {
            return Err(Error::invalid(
                "goal",
                format!("problem {:?} has a fixed target", problem.name()),
            ));
        }
        (Goal::Sampled { .. }, Some(goal)) if goal.len() == nx => goal,
        (Goal::Sampled { .. }, _) => {
            return Err(Error::invalid(
                "goal",
                format!(
                    "problem {:?} needs a goal of {nx} values ({})",
                    problem.name(),
                    state_names(problem)
                ),
            ));
        }
    };
    let law = NetworkLaw::load_for(dir, problem.name())
        .map_err(|e| Error::Internal(format!("the model: {e}")))?;
    let solution = ocp::solve_task(problem, objective, &x0, &goal, task.nodes, &settings);
    let converged = solution.converged();
    let horizon = if converged { solution.final_time } else { 10.0 };
    let plant = Plant::new(problem, objective, &goal);
    let flight = fly(
        &law,
        plant,
        &x0,
        horizon,
        1.0 / FLIGHT_SAMPLES_PER_S,
        &FlightSettings::default(),
    )
    .map_err(|e| Error::invalid("x0", format!("the policy cannot be flown from it: {e}")))?;
    Ok(Flights {
        problem: problem.name().to_owned(),
        policy_cost: flight.cost(objective),
        x0,
        target: goal,
        objective: objective.name.to_owned(),
        policy: Trajectory {
            t: flight.t,
            x: flight.x,
            u: flight.u,
        },
        optimal_cost: converged.then_some(solution.cost),
        optimal_status: serde_json::to_value(solution.status)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default(),
        optimal: converged.then_some(Trajectory {
            t: solution.t,
            x: solution.x,
            u: solution.u,
        }),
    })
}

fn state_names(problem: &dyn worker::problem::Problem) -> String {
    let names: Vec<&str> = problem.spec().states.iter().map(|v| v.name).collect();
    names.join(",")
}
