//! A sweep: one or more finished datasets × a grid of networks (units × layers ×
//! activation), each cell trained by a trainer and then evaluated.

use crate::spec::dataset::{DatasetSpec, WarmStartDigests};
use crate::spec::sweep::{Grid, Training};
use crate::spec::{self, SweepSpec};
use crate::store::{Db, now_ms, value_rows};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sqlx::AssertSqlSafe;
use std::collections::HashMap;

/// The oldest sweep (not cancelled) stored with exactly this spec (see `dataset::find`).
pub async fn find(db: &Db, spec: &SweepSpec) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM sweeps WHERE spec = ? AND state != 'cancelled' ORDER BY id LIMIT 1",
    )
    .bind(spec::stored(spec)?)
    .fetch_optional(&db.read)
    .await?)
}

/// The sweep stored with exactly this spec that [`find`] returns, or else the latest cancelled
/// one: what a report on the spec's cells reads.
pub async fn find_including_cancelled(db: &Db, spec: &SweepSpec) -> Result<Option<i64>> {
    Ok(match find(db, spec).await? {
        Some(id) => Some(id),
        None => sqlx::query_scalar(
            "SELECT id FROM sweeps WHERE spec = ? AND state = 'cancelled' ORDER BY id DESC LIMIT 1",
        )
        .bind(spec::stored(spec)?)
        .fetch_optional(&db.read)
        .await?,
    })
}

/// Creates the sweep with its cells and their training jobs in one transaction. Every
/// dataset must exist and not be cancelled; cells of a dataset still running wait for it.
pub async fn create(db: &Db, spec: &SweepSpec) -> Result<i64> {
    let mut tx = db.write.begin().await?;
    let id = create_in(&mut tx, spec, 0).await?;
    tx.commit().await?;
    Ok(id)
}

/// [`create`] inside the caller's transaction (which can then record an idempotency key
/// with it), at a queue priority.
pub async fn create_in(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    spec: &SweepSpec,
    priority: i64,
) -> Result<i64> {
    for (i, &dataset_id) in spec.datasets.iter().enumerate() {
        let state: Option<String> = sqlx::query_scalar("SELECT state FROM datasets WHERE id = ?")
            .bind(dataset_id)
            .fetch_optional(&mut **tx)
            .await?;
        match state.as_deref() {
            None => {
                return Err(Error::invalid(
                    format!("datasets[{i}]"),
                    format!("dataset {dataset_id} does not exist"),
                ));
            }
            Some("cancelled") => {
                return Err(Error::invalid(
                    format!("datasets[{i}]"),
                    format!("dataset {dataset_id} was cancelled"),
                ));
            }
            Some(_) => {}
        }
    }
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO sweeps (name, spec, state, created_at, priority) VALUES (?, ?, 'running', ?, ?) RETURNING id",
    )
    .bind(&spec.name)
    .bind(spec::stored(spec)?)
    .bind(now_ms())
    .bind(priority)
    .fetch_one(&mut **tx)
    .await?;
    let cells = spec.cells();
    for (chunk_index, chunk) in cells.chunks(200).enumerate() {
        let first = chunk_index * 200;
        let sql = format!(
            "INSERT INTO cells (sweep_id, idx, dataset_id, units, layers, activation) VALUES {}",
            value_rows(chunk.len(), 6)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (i, cell) in chunk.iter().enumerate() {
            q = q
                .bind(id)
                .bind((first + i) as i64)
                .bind(cell.dataset_id)
                .bind(cell.spec.units as i64)
                .bind(cell.spec.layers as i64)
                .bind(cell.spec.activation.to_string());
        }
        q.execute(&mut **tx).await?;
        crate::training_queue::enqueue_training(tx, id, first as i64, chunk.len()).await?;
    }
    Ok(id)
}

/// Adds cell `idx` of `spec`'s network on `dataset_id` to a sweep, its training queued (an
/// aggregation round's; its training job waits for the dataset to complete).
pub async fn add_cell(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    sweep_id: i64,
    idx: i64,
    dataset_id: i64,
    spec: &fleet_types::mlp::MlpSpec,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO cells (sweep_id, idx, dataset_id, units, layers, activation) VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(sweep_id)
    .bind(idx)
    .bind(dataset_id)
    .bind(spec.units as i64)
    .bind(spec.layers as i64)
    .bind(spec.activation.to_string())
    .execute(&mut **tx)
    .await?;
    crate::training_queue::enqueue_training(tx, sweep_id, idx, 1).await
}

/// A sweep's stored spec and queue priority.
pub async fn spec_of<'e, E>(e: E, sweep_id: i64) -> Result<(SweepSpec, i64)>
where
    E: sqlx::Executor<'e, Database = sqlx::Sqlite>,
{
    let row: Option<(String, i64)> =
        sqlx::query_as("SELECT spec, priority FROM sweeps WHERE id = ?")
            .bind(sweep_id)
            .fetch_optional(e)
            .await?;
    let (text, priority) = row.ok_or_else(|| Error::NotFound(format!("sweep {sweep_id}")))?;
    Ok((spec::from_stored(&text)?, priority))
}

#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq, utoipa::ToSchema)]
pub struct CellCounts {
    pub total: i64,
    pub queued: i64,
    pub running: i64,
    pub done: i64,
    pub failed: i64,
    pub cancelled: i64,
    /// Trained cells whose evaluation is done.
    pub evaluated: i64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct BestCell {
    pub dataset_id: i64,
    pub objective: String,
    pub activation: String,
    pub cell: i64,
    pub units: i64,
    pub layers: i64,
    pub test_mae_normalised: f64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SweepView {
    pub id: i64,
    pub name: String,
    /// `running`, `completed` or `cancelled`.
    pub state: String,
    /// Training-queue priority: higher first, oldest first within a priority.
    pub priority: i64,
    pub created_at: i64,
    pub finished_at: Option<i64>,
    pub datasets: Vec<i64>,
    pub grid: Grid,
    pub training: Training,
    /// Its on-policy aggregation (rounds, solves per round, pick); absent for a plain sweep.
    /// Each round's dataset and evaluation: `GET /api/v1/sweeps/{id}/rounds`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aggregation: Option<crate::spec::sweep::Aggregation>,
    pub cells: CellCounts,
    /// Lowest test MAE so far, per dataset and activation.
    pub best: Vec<BestCell>,
}

pub async fn view(db: &Db, id: i64) -> Result<SweepView> {
    views_between(db, id, id)
        .await?
        .pop()
        .ok_or_else(|| Error::NotFound(format!("sweep {id}")))
}

#[derive(sqlx::FromRow)]
struct SweepRow {
    id: i64,
    name: String,
    spec: String,
    state: String,
    created_at: i64,
    finished_at: Option<i64>,
    priority: i64,
}

/// A trained cell, with its dataset's spec.
#[derive(sqlx::FromRow)]
struct BestRow {
    sweep_id: i64,
    dataset_id: i64,
    activation: String,
    idx: i64,
    units: i64,
    layers: i64,
    mae_normalised: f64,
    spec: String,
}

/// The views of the sweeps with ids in `first..=last`, by id, in three queries whatever
/// their number (the dashboard polls the list).
async fn views_between(db: &Db, first: i64, last: i64) -> Result<Vec<SweepView>> {
    let rows: Vec<SweepRow> = sqlx::query_as(
        "SELECT id, name, spec, state, created_at, finished_at, priority FROM sweeps \
         WHERE id BETWEEN ? AND ? ORDER BY id",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?;
    let mut counts: HashMap<i64, CellCounts> = HashMap::new();
    let by_state: Vec<(i64, String, String, i64)> = sqlx::query_as(
        "SELECT sweep_id, kind, state, COUNT(*) FROM training_jobs WHERE sweep_id BETWEEN ? AND ? \
         GROUP BY sweep_id, kind, state",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?;
    for (sweep, kind, state, n) in by_state {
        let cells = counts.entry(sweep).or_default();
        if kind == "evaluate" {
            if state == "done" {
                cells.evaluated += n;
            }
            continue;
        }
        cells.total += n;
        match state.as_str() {
            "queued" => cells.queued += n,
            "leased" => cells.running += n,
            "done" => cells.done += n,
            "failed" => cells.failed += n,
            _ => cells.cancelled += n,
        }
    }
    let mut best: HashMap<i64, Vec<BestCell>> = HashMap::new();
    let best_rows: Vec<BestRow> = sqlx::query_as(
        "SELECT c.sweep_id, c.dataset_id, c.activation, c.idx, c.units, c.layers, c.mae_normalised, \
         d.spec FROM cells c JOIN datasets d ON d.id = c.dataset_id \
         WHERE c.sweep_id BETWEEN ? AND ? AND c.mae_normalised IS NOT NULL \
         ORDER BY c.sweep_id, c.dataset_id, c.activation, c.mae_normalised, c.idx",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?;
    for row in best_rows {
        let best = best.entry(row.sweep_id).or_default();
        if best
            .last()
            .is_some_and(|b| b.dataset_id == row.dataset_id && b.activation == row.activation)
        {
            continue;
        }
        best.push(BestCell {
            dataset_id: row.dataset_id,
            objective: objective_of(&row.spec),
            activation: row.activation,
            cell: row.idx,
            units: row.units,
            layers: row.layers,
            test_mae_normalised: row.mae_normalised,
        });
    }
    rows.into_iter()
        .map(|row| {
            let spec: SweepSpec = spec::from_stored(&row.spec)?;
            Ok(SweepView {
                id: row.id,
                name: row.name,
                state: row.state,
                priority: row.priority,
                created_at: row.created_at,
                finished_at: row.finished_at,
                datasets: spec.datasets,
                grid: spec.grid,
                training: spec.training,
                aggregation: spec.aggregation,
                cells: counts.remove(&row.id).unwrap_or_default(),
                best: best.remove(&row.id).unwrap_or_default(),
            })
        })
        .collect()
}

/// The objective of a stored dataset spec.
pub fn objective_of(dataset_spec: &str) -> String {
    serde_json::from_str::<Value>(dataset_spec)
        .ok()
        .and_then(|v| v["objective"].as_str().map(str::to_owned))
        .unwrap_or_default()
}

pub async fn list(db: &Db) -> Result<Vec<SweepView>> {
    Ok(list_page(db, i64::MAX, 0).await?.1)
}

/// The total count and one page of sweeps, oldest first.
pub async fn list_page(db: &Db, limit: i64, offset: i64) -> Result<(i64, Vec<SweepView>)> {
    let (total, range) = crate::store::page_range(db, "sweeps", limit, offset).await?;
    Ok(match range {
        Some((first, last)) => (total, views_between(db, first, last).await?),
        None => (total, Vec::new()),
    })
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, utoipa::ToSchema)]
pub struct EpochView {
    pub epoch: i64,
    pub train_loss: f64,
    pub validation_loss: f64,
    pub learning_rate: f64,
    pub seconds: f64,
    pub improved: bool,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct CellView {
    pub cell: i64,
    pub dataset_id: i64,
    pub objective: String,
    pub units: i64,
    pub layers: i64,
    pub activation: String,
    /// The training job's state: queued, running, done, failed or cancelled.
    pub state: String,
    pub trainer_id: Option<i64>,
    pub attempts: i64,
    pub last_error: Option<String>,
    pub epochs: i64,
    pub best_epoch: Option<i64>,
    pub best_validation_loss: Option<f64>,
    #[schema(value_type = Option<Object>)]
    pub test: Option<Value>,
    /// queued, running, done, failed, or null before training finishes.
    pub evaluation_state: Option<String>,
    #[schema(value_type = Option<Object>)]
    pub model_urls: Option<Value>,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct CellDetail {
    #[serde(flatten)]
    pub cell: CellView,
    pub history: Vec<EpochView>,
    #[schema(value_type = Option<Object>)]
    pub lr_finder: Option<Value>,
    #[schema(value_type = Option<Object>)]
    pub stop_reason: Option<Value>,
    /// Every training try (`fleet_types::training::TrainingTry`: its initial rate, epochs,
    /// stop reason and why, the kept one marked): more than one when a try diverged.
    #[schema(value_type = Option<Vec<Object>>)]
    pub tries: Option<Value>,
    #[schema(value_type = Option<Object>)]
    pub evaluation: Option<Value>,
}

#[derive(sqlx::FromRow)]
struct CellRow {
    idx: i64,
    dataset_id: i64,
    units: i64,
    layers: i64,
    activation: String,
    epochs: i64,
    best_epoch: Option<i64>,
    best_validation_loss: Option<f64>,
    report: Option<String>,
    evaluation: Option<String>,
    dataset_spec: String,
    state: String,
    trainer_id: Option<i64>,
    attempts: i64,
    last_error: Option<String>,
    evaluation_state: Option<String>,
}

const CELL_SELECT: &str = "SELECT c.idx, c.dataset_id, c.units, c.layers, c.activation, c.epochs, c.best_epoch, \
     c.best_validation_loss, c.report, c.evaluation, d.spec AS dataset_spec, t.state, t.trainer_id, t.attempts, \
     t.last_error, e.state AS evaluation_state \
     FROM cells c JOIN datasets d ON d.id = c.dataset_id \
     JOIN training_jobs t ON t.sweep_id = c.sweep_id AND t.cell = c.idx AND t.kind = 'train' \
     LEFT JOIN training_jobs e ON e.sweep_id = c.sweep_id AND e.cell = c.idx AND e.kind = 'evaluate' \
     WHERE c.sweep_id = ?";

fn json_of(text: &Option<String>) -> Option<Value> {
    text.as_deref().and_then(|t| serde_json::from_str(t).ok())
}

fn cell_view(sweep_id: i64, row: &CellRow) -> CellView {
    let report = json_of(&row.report);
    let model_urls = report.as_ref().map(|_| {
        let url = |file: &str| format!("/api/v1/sweeps/{sweep_id}/cells/{}/model/{file}", row.idx);
        json!({
            "safetensors": url(fleet_types::model::SAFETENSORS_FILE),
            "card": url(fleet_types::model::CARD_FILE),
            "record": url(fleet_types::model::RECORD_FILE),
            "report": url(fleet_types::model::REPORT_FILE),
        })
    });
    CellView {
        cell: row.idx,
        dataset_id: row.dataset_id,
        objective: objective_of(&row.dataset_spec),
        units: row.units,
        layers: row.layers,
        activation: row.activation.clone(),
        state: if row.state == "leased" {
            "running".into()
        } else {
            row.state.clone()
        },
        trainer_id: row.trainer_id.filter(|_| row.state == "leased"),
        attempts: row.attempts,
        last_error: row.last_error.clone(),
        epochs: row.epochs,
        best_epoch: row.best_epoch,
        best_validation_loss: row.best_validation_loss,
        test: report.as_ref().map(|r| r["test"].clone()),
        evaluation_state: row
            .evaluation_state
            .as_deref()
            .map(|s| if s == "leased" { "running" } else { s }.to_owned()),
        model_urls,
    }
}

/// A cell's stored results with the wall time of its training and evaluation jobs.
#[derive(Debug, sqlx::FromRow)]
pub struct CellOutcome {
    pub dataset_id: i64,
    pub epochs: i64,
    pub units: i64,
    pub layers: i64,
    pub activation: String,
    /// The trainer's `TrainingReport` as JSON, its history moved to the epochs table.
    pub report: Option<String>,
    /// The `Evaluation` as JSON.
    pub evaluation: Option<String>,
    pub training_s: Option<f64>,
    pub evaluation_s: Option<f64>,
    /// The training job's state: queued, running, done, failed or cancelled.
    pub state: String,
    pub last_error: Option<String>,
}

/// Every cell of the sweep, by index, with what it measured.
pub async fn outcomes(db: &Db, sweep_id: i64) -> Result<Vec<CellOutcome>> {
    Ok(sqlx::query_as(
        "SELECT c.dataset_id, c.epochs, c.units, c.layers, c.activation, c.report, c.evaluation, \
         (SELECT (t.finished_at - t.started_at) / 1e3 FROM training_jobs t \
          WHERE t.sweep_id = c.sweep_id AND t.cell = c.idx AND t.kind = 'train' AND t.state = 'done') AS training_s, \
         (SELECT (t.finished_at - t.started_at) / 1e3 FROM training_jobs t \
          WHERE t.sweep_id = c.sweep_id AND t.cell = c.idx AND t.kind = 'evaluate' AND t.state = 'done') AS evaluation_s, \
         j.state, j.last_error \
         FROM cells c JOIN training_jobs j ON j.sweep_id = c.sweep_id AND j.cell = c.idx AND j.kind = 'train' \
         WHERE c.sweep_id = ? ORDER BY c.idx",
    )
    .bind(sweep_id)
    .fetch_all(&db.read)
    .await?)
}

pub async fn cells(db: &Db, sweep_id: i64) -> Result<Vec<CellView>> {
    Ok(cells_page(db, sweep_id, i64::MAX, 0).await?.1)
}

/// The cell count and one page of the sweep's cells, by index.
pub async fn cells_page(
    db: &Db,
    sweep_id: i64,
    limit: i64,
    offset: i64,
) -> Result<(i64, Vec<CellView>)> {
    view(db, sweep_id).await?;
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM cells WHERE sweep_id = ?")
        .bind(sweep_id)
        .fetch_one(&db.read)
        .await?;
    let sql = format!("{CELL_SELECT} ORDER BY c.idx LIMIT ? OFFSET ?");
    let rows: Vec<CellRow> = sqlx::query_as(AssertSqlSafe(sql))
        .bind(sweep_id)
        .bind(limit)
        .bind(offset)
        .fetch_all(&db.read)
        .await?;
    Ok((total, rows.iter().map(|r| cell_view(sweep_id, r)).collect()))
}

pub async fn cell(db: &Db, sweep_id: i64, idx: i64) -> Result<CellDetail> {
    let sql = format!("{CELL_SELECT} AND c.idx = ?");
    let row: Option<CellRow> = sqlx::query_as(AssertSqlSafe(sql))
        .bind(sweep_id)
        .bind(idx)
        .fetch_optional(&db.read)
        .await?;
    let Some(row) = row else {
        return Err(Error::NotFound(format!("cell {idx} of sweep {sweep_id}")));
    };
    let history: Vec<(i64, f64, f64, f64, f64, bool)> = sqlx::query_as(
        "SELECT epoch, train_loss, validation_loss, learning_rate, seconds, improved FROM cell_epochs \
         WHERE sweep_id = ? AND cell = ? ORDER BY epoch",
    )
    .bind(sweep_id)
    .bind(idx)
    .fetch_all(&db.read)
    .await?;
    let report = json_of(&row.report);
    Ok(CellDetail {
        cell: cell_view(sweep_id, &row),
        history: history
            .into_iter()
            .map(
                |(epoch, train_loss, validation_loss, learning_rate, seconds, improved)| {
                    EpochView {
                        epoch,
                        train_loss,
                        validation_loss,
                        learning_rate,
                        seconds,
                        improved,
                    }
                },
            )
            .collect(),
        lr_finder: report.as_ref().map(|r| r["lr_finder"].clone()),
        stop_reason: report.as_ref().map(|r| r["stop_reason"].clone()),
        tries: report.as_ref().and_then(|r| r.get("tries").cloned()),
        evaluation: json_of(&row.evaluation),
    })
}

/// The path of one of a trained cell's model files, for download.
pub async fn model_file(
    db: &Db,
    data_dir: &std::path::Path,
    sweep_id: i64,
    cell: i64,
    name: &str,
) -> Result<std::path::PathBuf> {
    if !crate::paths::MODEL_FILES.contains(&name) {
        return Err(Error::NotFound(format!(
            "model file {name:?} (one of {})",
            crate::paths::MODEL_FILES.join(", ")
        )));
    }
    let trained: Option<Option<i64>> =
        sqlx::query_scalar("SELECT trained_at FROM cells WHERE sweep_id = ? AND idx = ?")
            .bind(sweep_id)
            .bind(cell)
            .fetch_optional(&db.read)
            .await?;
    match trained {
        Some(Some(_)) => Ok(crate::paths::model_dir(data_dir, sweep_id, cell).join(name)),
        Some(None) => Err(Error::NotFound(format!(
            "model of cell {cell} of sweep {sweep_id} (not trained yet)"
        ))),
        None => Err(Error::NotFound(format!("cell {cell} of sweep {sweep_id}"))),
    }
}

/// Checks a dataset spec's `warm_start_model` against the store, where given: the cell is
/// trained and its model is the spec's problem's. Its files' digests, for the jobs; errors name
/// the field.
pub async fn warm_start_digests(
    db: &Db,
    data_dir: &std::path::Path,
    spec: &DatasetSpec,
) -> Result<Option<WarmStartDigests>> {
    const FIELD: &str = "warm_start_model";
    let Some(model) = spec.warm_start_model else {
        return Ok(None);
    };
    let (sweep, cell) = (model.sweep as i64, i64::from(model.cell));
    let mut paths = Vec::new();
    for name in worker::policy::POLICY_FILES {
        let path = model_file(db, data_dir, sweep, cell, name)
            .await
            .map_err(|e| Error::invalid(FIELD, e.to_string()))?;
        paths.push(path);
    }
    let dir = paths[0].parent().unwrap_or(data_dir).to_owned();
    let problem = spec.problem.clone();
    tokio::task::spawn_blocking(move || {
        let card =
            worker::policy::load_card(&dir).map_err(|e| Error::invalid(FIELD, e.to_string()))?;
        if card.problem != problem {
            return Err(Error::invalid(
                FIELD,
                format!(
                    "cell {cell} of sweep {sweep} is a policy of problem {:?}, not {problem:?}",
                    card.problem
                ),
            ));
        }
        let digest = |path: &std::path::PathBuf| {
            worker::policy::file_sha256(path).map_err(|e| Error::io(path, e))
        };
        Ok(Some(WarmStartDigests {
            card_sha256: digest(&paths[0])?,
            weights_sha256: digest(&paths[1])?,
        }))
    })
    .await
    .map_err(|e| Error::Internal(format!("checking the warm-start model: {e}")))?
}
