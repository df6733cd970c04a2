//! A trained cell's policy flown from a chosen initial state next to the optimal trajectory
//! from the same state, for the dashboard's flight page.

use crate::store::Db;
use crate::{Error, Result};
use fleet_types::evaluation::flight::{FlightSettings, fly};
use fleet_types::evaluation::law::NetworkLaw;
use serde::Serialize;
use std::path::Path;
use worker::dynamics::{NX, State};
use worker::ocp::{self, OcpSettings, Solution};

/// Samples per second of the flown policy.
const FLIGHT_SAMPLES_PER_S: f64 = 100.0;

#[derive(Debug, Serialize)]
pub struct Trajectory {
    pub t: Vec<f64>,
    pub x: Vec<State>,
    pub u: Vec<[f64; 2]>,
}

#[derive(Debug, Serialize)]
pub struct Flights {
    pub x0: State,
    pub target: State,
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

/// `x0` as the query gives it: five comma-separated numbers.
pub fn parse_x0(raw: Option<&str>) -> Result<State> {
    let raw = raw.ok_or_else(|| Error::invalid("x0", "missing: give x,vx,z,vz,theta"))?;
    let values: Vec<f64> = raw
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::invalid("x0", format!("{raw:?}: {e}")))?;
    let x0: State = values
        .as_slice()
        .try_into()
        .map_err(|_| Error::invalid("x0", format!("{} values, not {NX}", values.len())))?;
    if x0.iter().any(|v| !v.is_finite() || v.abs() > 1e3) {
        return Err(Error::invalid(
            "x0",
            "every value must be finite and below 1e3 in magnitude",
        ));
    }
    Ok(x0)
}

pub async fn fly_cell(
    db: &Db,
    data_dir: &Path,
    specs: &crate::Coordinator,
    sweep_id: i64,
    cell: i64,
    x0: State,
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
    let dir = crate::paths::model_dir(data_dir, sweep_id, cell);
    // The evaluation's flight (fleet_types) flies the quadcopter only, until it is generic.
    let quadcopter_only =
        || Error::invalid("cell", "flights are flown for quadcopter datasets only");
    if spec.problem != worker::problem::DEFAULT {
        return Err(quadcopter_only());
    }
    let objective: ocp::Objective = spec.objective.parse()?;
    let target: State = spec
        .target()?
        .and_then(|t| t.try_into().ok())
        .ok_or_else(quadcopter_only)?;
    let nodes = spec.nodes as usize;
    tokio::task::spawn_blocking(move || {
        let law = NetworkLaw::load(&dir).map_err(|e| Error::Internal(format!("the model: {e}")))?;
        let settings = OcpSettings {
            nodes,
            ..OcpSettings::default()
        };
        let solution: Solution = ocp::solve(objective, &x0, &target, &settings);
        let converged = solution.converged();
        let horizon = if converged { solution.final_time } else { 10.0 };
        let flight = fly(
            &law,
            &settings.params,
            &x0,
            horizon,
            1.0 / FLIGHT_SAMPLES_PER_S,
            &FlightSettings::default(),
        )
        .map_err(|e| Error::invalid("x0", format!("the policy cannot be flown from it: {e}")))?;
        Ok(Flights {
            x0,
            target,
            objective: objective.to_string(),
            policy_cost: flight.cost(objective, settings.toc_alpha),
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
    })
    .await
    .map_err(|e| Error::Internal(format!("flight task: {e}")))?
}
