//! On-policy aggregation sweeps (DAgger, issue 28): the round loop.
//!
//! A sweep with an `aggregation` trains one network per round, round r being cell r. Round 0
//! trains on the sweep's dataset. When round r's cell is evaluated (and r < `rounds`), the
//! trainer has also flown it from fresh starts (drawn from the dataset's boxes with the
//! round's seed, which the evaluate job carries) and sent back the visited states it picked
//! (`fleet_types::evaluation::aggregation`); they become the tasks of a new dataset, whose
//! spec records its lineage (sweep, round r + 1, parent = round r's dataset), solved by the
//! fleet to their goals. Its cell, round r + 1, waits for it like any cell and trains on the
//! shards of every round's dataset so far (the job's `lineage`); only the sweep's own
//! dataset's test trajectories are held out, so every round is evaluated on the same flights.
//!
//! The round's dataset, cell and training job are created in the transaction that stores the
//! evaluation, so a refused pick stores nothing and a repeated evaluation adds no round.

use crate::spec::dataset::Lineage;
use crate::spec::{DatasetSpec, SweepSpec};
use crate::store::Db;
use crate::{Coordinator, Error, Result, dataset, sweep, training_queue};
use fleet_proto::v1;
use fleet_types::evaluation::Evaluation;
use serde::Serialize;
use sqlx::{Sqlite, Transaction};
use worker::problem::{Goal, Task};

/// A training job as `training_queue::lease` hands it out, with what an aggregation sweep
/// adds: the datasets of the earlier rounds, and for the evaluation of a round that another
/// follows, the fresh starts to fly and how to pick.
pub async fn lease(
    c: &Coordinator,
    trainer_id: u64,
    want_job: bool,
) -> Result<Option<v1::TrainingJob>> {
    let Some(mut job) = training_queue::lease(c, trainer_id, want_job).await? else {
        return Ok(None);
    };
    let sweep_id = job.sweep_id as i64;
    let (spec, _) = sweep::spec_of(&c.db.read, sweep_id).await?;
    let Some(aggregation) = &spec.aggregation else {
        return Ok(Some(job));
    };
    let round = job.cell;
    for dataset_id in round_datasets(&c.db, sweep_id, round).await? {
        job.lineage.push(v1::LineageShards {
            dataset_id: dataset_id as u64,
            shards: training_queue::shard_files(&c.db.read, dataset_id).await?,
        });
    }
    if job.kind == v1::TrainingJobKind::Evaluate as i32 && round < aggregation.rounds {
        let own = own_dataset(&spec)?;
        let base = c.spec(own).await?;
        let seed = round_seed(base.seed, round);
        let starts = fresh_starts(&base, seed, aggregation.flights())?;
        job.pick = Some(v1::AggregationPick {
            pick: aggregation.pick.to_string(),
            count: aggregation.solves_per_round as u32,
            starts,
            seed,
        });
    }
    Ok(Some(job))
}

/// The sweep's own dataset: an aggregation sweep has exactly one (validated).
fn own_dataset(spec: &SweepSpec) -> Result<i64> {
    spec.datasets
        .first()
        .copied()
        .ok_or_else(|| Error::Internal("an aggregation sweep without a dataset".into()))
}

/// The datasets of rounds `0..round`, in round order.
async fn round_datasets(db: &Db, sweep_id: i64, round: u32) -> Result<Vec<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT dataset_id FROM cells WHERE sweep_id = ? AND idx < ? ORDER BY idx",
    )
    .bind(sweep_id)
    .bind(i64::from(round))
    .fetch_all(&db.read)
    .await?)
}

/// The seed of round `round`'s fresh starts (and of the picker's choices): the dataset's seed
/// mixed with the round, so no round flies the dataset's own starts.
pub fn round_seed(seed: u64, round: u32) -> u64 {
    fleet_types::evaluation::aggregation::mix(seed, u64::from(round))
}

/// `count` starts from `base`'s boxes (and its target or goal box) with `seed`, as a
/// dataset of that seed would draw them.
fn fresh_starts(base: &DatasetSpec, seed: u64, count: u64) -> Result<Vec<v1::InitialState>> {
    let draw = DatasetSpec {
        seed,
        trajectories: count,
        ..base.clone()
    };
    let sampled = draw.sampled_goals()?;
    Ok(draw
        .tasks()?
        .enumerate()
        .map(|(i, task)| v1::InitialState {
            trajectory_id: i as u64,
            x0: task.x0,
            goal: if sampled { task.goal } else { Vec::new() },
        })
        .collect())
}

/// Stores an evaluation (`training_queue::record_evaluation`), starts the next round where
/// the sweep aggregates and this round is followed by another, and completes the sweep once
/// nothing is left, all in one transaction.
pub async fn complete_evaluation(c: &Coordinator, r: &v1::EvaluationResult) -> Result<()> {
    let mut tx = c.db.write.begin().await?;
    let job = training_queue::record_evaluation(&mut tx, r).await?;
    let (spec, priority) = sweep::spec_of(&mut *tx, job.sweep_id).await?;
    match &spec.aggregation {
        Some(aggregation) if job.cell < i64::from(aggregation.rounds) => {
            if r.picked.len() as u64 > aggregation.solves_per_round {
                return Err(Error::invalid(
                    "picked",
                    format!(
                        "{} states, the round solves at most {}",
                        r.picked.len(),
                        aggregation.solves_per_round
                    ),
                ));
            }
            next_round(
                c,
                &mut tx,
                &spec,
                priority,
                job.sweep_id,
                job.cell,
                &r.picked,
            )
            .await?;
        }
        _ if !r.picked.is_empty() => {
            return Err(Error::invalid(
                "picked",
                "states picked for a round that no other follows",
            ));
        }
        _ => {}
    }
    training_queue::finish_sweep_if_done(&mut tx, job.sweep_id).await?;
    tx.commit().await?;
    Ok(())
}

/// Round `round + 1`: a dataset of the picked states (lineage: this sweep, that round, round
/// `round`'s dataset as parent) and its cell. Nothing is added when the round exists already
/// (an evaluation run again), and the aggregation ends early when nothing was picked.
async fn next_round(
    c: &Coordinator,
    tx: &mut Transaction<'_, Sqlite>,
    spec: &SweepSpec,
    priority: i64,
    sweep_id: i64,
    round: i64,
    picked: &[v1::InitialState],
) -> Result<()> {
    let next = round + 1;
    let exists: Option<i64> =
        sqlx::query_scalar("SELECT idx FROM cells WHERE sweep_id = ? AND idx = ?")
            .bind(sweep_id)
            .bind(next)
            .fetch_optional(&mut **tx)
            .await?;
    if exists.is_some() {
        return Ok(());
    }
    if picked.is_empty() {
        tracing::warn!(
            sweep_id,
            round,
            "no visited state could be picked; the aggregation ends at this round"
        );
        return Ok(());
    }
    let parent: i64 =
        sqlx::query_scalar("SELECT dataset_id FROM cells WHERE sweep_id = ? AND idx = ?")
            .bind(sweep_id)
            .bind(round)
            .fetch_one(&mut **tx)
            .await?;
    let base = c.spec(own_dataset(spec)?).await?;
    let tasks = checked_tasks(&base, picked)?;
    let child = DatasetSpec {
        trajectories: tasks.len() as u64,
        seed: round_seed(base.seed, round as u32),
        lineage: Some(Lineage {
            sweep: sweep_id,
            round: next as u32,
            parent,
        }),
        ..(*base).clone()
    };
    let dataset_id = dataset::create_with_tasks_in(tx, &child, priority, tasks.into_iter()).await?;
    let network = spec
        .cells()
        .first()
        .map(|cell| cell.spec)
        .ok_or_else(|| Error::Internal("an aggregation sweep without a network".into()))?;
    sweep::add_cell(tx, sweep_id, next, dataset_id, &network).await?;
    tracing::info!(
        sweep_id,
        round = next,
        dataset_id,
        solves = child.trajectories,
        "aggregation round started"
    );
    Ok(())
}

/// The picked states as tasks of `base`'s problem, each checked as a dataset's start is: nx
/// finite values within the problem's state bounds, and a goal of nx finite values within its
/// goal box where goals are sampled (none for a fixed target, which is `base`'s). The error
/// names the state: `picked[3].x0`.
fn checked_tasks(base: &DatasetSpec, picked: &[v1::InitialState]) -> Result<Vec<Task>> {
    let problem = base.problem()?;
    let spec = problem.spec();
    let nx = problem.nx();
    let target = base.target()?;
    picked
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let field = |name: &str| format!("picked[{i}].{name}");
            let bounded = p.x0.iter().zip(&spec.states).all(|(v, s)| {
                v.is_finite() && s.lower <= *v && *v <= s.upper
            });
            if p.x0.len() != nx || !bounded {
                return Err(Error::invalid(
                    field("x0"),
                    format!(
                        "expected {nx} finite values within problem {}'s state bounds, got {:?}",
                        spec.name, p.x0
                    ),
                ));
            }
            let goal = match (&spec.goal, &target) {
                (Goal::Sampled { .. }, _) => {
                    let inside = p.goal.len() == nx
                        && p.goal.iter().all(|v| v.is_finite())
                        && spec.goal.contains(&p.goal);
                    if !inside {
                        return Err(Error::invalid(
                            field("goal"),
                            format!(
                                "expected {nx} finite values within problem {}'s goal box, got {:?}",
                                spec.name, p.goal
                            ),
                        ));
                    }
                    p.goal.clone()
                }
                (Goal::Fixed { .. }, Some(target)) if p.goal.is_empty() => target.clone(),
                (Goal::Fixed { .. }, _) => {
                    return Err(Error::invalid(
                        field("goal"),
                        "expected none: the dataset's target is fixed",
                    ));
                }
            };
            Ok(Task {
                x0: p.x0.clone(),
                goal,
            })
        })
        .collect()
}

/// One round of an aggregation sweep: what it added and how its network flew.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RoundView {
    /// 0 for the sweep's own dataset.
    pub round: i64,
    /// The round's cell (`/api/v1/sweeps/{id}/cells/{cell}`).
    pub cell: i64,
    /// The dataset this round added (round 0: the sweep's own).
    pub dataset_id: i64,
    /// The previous round's dataset; null for round 0.
    pub parent_dataset_id: Option<i64>,
    /// Trajectories the round's dataset asked the fleet for.
    pub solves: i64,
    /// Of them, converged.
    pub converged: i64,
    /// Trajectories over this and every earlier round.
    pub total_solves: i64,
    /// The round's dataset's state: running, completed or cancelled.
    pub dataset_state: String,
    /// The cell's training state: queued, running, done, failed or cancelled.
    pub training_state: String,
    /// Training trajectories the network was trained on (its report's), null until trained.
    pub trained_on: Option<i64>,
    pub test_mae_normalised: Option<f64>,
    /// The round's evaluation, null until evaluated.
    pub evaluation: Option<RoundEvaluation>,
}

/// The figures of a round's evaluation that the comparison reads.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct RoundEvaluation {
    /// Algorithm 1's test flights.
    pub flights: usize,
    /// Flights or re-solves that failed.
    pub failed: usize,
    /// Mean and median relative optimality (j^π − j*) / j*, %.
    pub optimality_mean_pct: Option<f64>,
    pub optimality_median_pct: Option<f64>,
    /// GCImOpt's success rate.
    pub success_rate: Option<f64>,
    /// Per stability radius, the share of flights that entered the ball (the quadcopter's).
    pub balls: Vec<BallShare>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct BallShare {
    pub radius: f64,
    pub share: f64,
}

#[derive(sqlx::FromRow)]
struct RoundRow {
    idx: i64,
    dataset_id: i64,
    spec: String,
    state: String,
    trajectories: i64,
    converged: i64,
    training_state: String,
    report: Option<String>,
    mae_normalised: Option<f64>,
    evaluation: Option<String>,
}

/// The rounds of an aggregation sweep so far, in order; empty for a plain sweep.
pub async fn rounds(db: &Db, sweep_id: i64) -> Result<Vec<RoundView>> {
    let (spec, _) = sweep::spec_of(&db.read, sweep_id).await?;
    if spec.aggregation.is_none() {
        return Ok(Vec::new());
    }
    let rows: Vec<RoundRow> = sqlx::query_as(
        "SELECT c.idx, c.dataset_id, d.spec, d.state, d.trajectories, d.converged, \
         j.state AS training_state, c.report, c.mae_normalised, c.evaluation \
         FROM cells c JOIN datasets d ON d.id = c.dataset_id \
         JOIN training_jobs j ON j.sweep_id = c.sweep_id AND j.cell = c.idx AND j.kind = 'train' \
         WHERE c.sweep_id = ? ORDER BY c.idx",
    )
    .bind(sweep_id)
    .fetch_all(&db.read)
    .await?;
    let mut total = 0;
    let mut views = Vec::with_capacity(rows.len());
    for row in rows {
        total += row.trajectories;
        let lineage = crate::spec::from_stored::<DatasetSpec>(&row.spec)?.lineage;
        let report: Option<serde_json::Value> = row
            .report
            .as_deref()
            .and_then(|t| serde_json::from_str(t).ok());
        views.push(RoundView {
            round: row.idx,
            cell: row.idx,
            dataset_id: row.dataset_id,
            parent_dataset_id: lineage.map(|l| l.parent),
            solves: row.trajectories,
            converged: row.converged,
            total_solves: total,
            dataset_state: row.state,
            training_state: if row.training_state == "leased" {
                "running".into()
            } else {
                row.training_state
            },
            trained_on: report.and_then(|r| r["dataset"]["train"]["trajectories"].as_i64()),
            test_mae_normalised: row.mae_normalised,
            evaluation: row
                .evaluation
                .as_deref()
                .and_then(|t| serde_json::from_str::<Evaluation>(t).ok())
                .map(|e| summarise(&e)),
        });
    }
    Ok(views)
}

fn summarise(e: &Evaluation) -> RoundEvaluation {
    let errors = e.optimality.relative_error.as_ref();
    RoundEvaluation {
        flights: e.optimality.trajectories,
        failed: e.optimality.failures.len(),
        optimality_mean_pct: errors.map(|s| 100.0 * s.mean),
        optimality_median_pct: errors.map(|s| 100.0 * s.median),
        success_rate: e.success.as_ref().map(|s| s.rate),
        balls: e
            .stability
            .as_ref()
            .map(|s| {
                s.radii
                    .iter()
                    .map(|r| BallShare {
                        radius: r.radius,
                        share: r.entered as f64 / s.flights.max(1) as f64,
                    })
                    .collect()
            })
            .unwrap_or_default(),
    }
}
