//! A sweep: one or more finished datasets × a grid of networks (units × layers ×
//! activation), each cell trained by a trainer and then evaluated.

use crate::store::{Db, now_ms, value_rows};
use crate::{Error, Result};
use fleet_types::cell::CellSettings;
use fleet_types::dataset::SplitSpec;
use fleet_types::evaluation::EvaluationSettings;
use fleet_types::lr_finder::LrFinderSettings;
use fleet_types::mlp::{Activation, MlpSpec};
use fleet_types::training::{LearningRate, TrainSettings};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use sqlx::AssertSqlSafe;
use std::collections::HashMap;

/// The paper's largest network is 1000 units × 10 layers; a little headroom, no more, so a
/// typo cannot queue a network that no trainer can hold.
pub const MAX_UNITS: u64 = 4096;
pub const MAX_LAYERS: u64 = 32;
/// More cells than the paper's full grid (5 × 10 × 2 per objective) by a wide margin.
pub const MAX_CELLS: usize = 2000;
const MAX_NAME_LEN: usize = 200;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    pub units: Vec<usize>,
    pub layers: Vec<usize>,
    pub activations: Vec<Activation>,
}

/// A validated sweep request, every default filled in.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSpec {
    pub name: String,
    pub datasets: Vec<i64>,
    pub grid: Grid,
    pub settings: CellSettings,
}

/// One cell of the grid, in the order cells are numbered: dataset-major, then units,
/// layers, activation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellKey {
    pub dataset_id: i64,
    pub spec: MlpSpec,
}

impl SweepSpec {
    /// Parses and validates a JSON request body; the error names the first bad field.
    pub fn from_json(body: &[u8]) -> Result<Self> {
        let value: Value = serde_json::from_slice(body)
            .map_err(|e| Error::invalid("body", format!("not valid JSON: {e}")))?;
        let Value::Object(fields) = value else {
            return Err(Error::invalid("body", "expected a JSON object"));
        };
        known_fields(
            &fields,
            "",
            &["name", "datasets", "grid", "training", "evaluation"],
        )?;
        let name = match fields.get("name") {
            None => String::new(),
            Some(Value::String(s)) if s.len() <= MAX_NAME_LEN => s.clone(),
            Some(_) => {
                return Err(Error::invalid(
                    "name",
                    format!("expected a string of at most {MAX_NAME_LEN} bytes"),
                ));
            }
        };
        let datasets = distinct_list(&fields, "datasets", |v, field| {
            v.as_i64()
                .filter(|&id| id > 0)
                .ok_or_else(|| Error::invalid(field, format!("expected a dataset id, got {v}")))
        })?;
        if let Some(i) = (1..datasets.len()).find(|&i| datasets[..i].contains(&datasets[i])) {
            return Err(Error::invalid(
                format!("datasets[{i}]"),
                format!("dataset {} is listed twice", datasets[i]),
            ));
        }
        let grid = match fields.get("grid") {
            Some(Value::Object(grid)) => parse_grid(grid)?,
            Some(_) => return Err(Error::invalid("grid", "expected an object")),
            None => return Err(Error::invalid("grid", "missing")),
        };
        let cells = datasets.len() * grid.units.len() * grid.layers.len() * grid.activations.len();
        if cells > MAX_CELLS {
            return Err(Error::invalid(
                "grid",
                format!("{cells} cells is more than the {MAX_CELLS} a sweep may have"),
            ));
        }
        let mut settings = match fields.get("training") {
            None => parse_training(&Map::new())?,
            Some(Value::Object(t)) => parse_training(t)?,
            Some(_) => return Err(Error::invalid("training", "expected an object")),
        };
        settings.evaluation = match fields.get("evaluation") {
            None => EvaluationSettings::default(),
            Some(Value::Object(e)) => parse_evaluation(e)?,
            Some(_) => return Err(Error::invalid("evaluation", "expected an object")),
        };
        Ok(Self {
            name,
            datasets,
            grid,
            settings,
        })
    }

    /// The same JSON shape the API accepts, with defaults made explicit.
    pub fn to_json(&self) -> Value {
        let t = &self.settings.training;
        json!({
            "name": self.name,
            "datasets": self.datasets,
            "grid": self.grid,
            "training": {
                "batch_size": t.batch_size,
                "max_epochs": t.max_epochs,
                "early_stopping_patience": t.early_stopping_patience,
                "plateau_patience": t.plateau_patience,
                "plateau_factor": t.plateau_factor,
                "plateau_min_delta": t.plateau_min_delta,
                "early_stopping_min_delta": t.early_stopping_min_delta,
                "learning_rate": match t.learning_rate {
                    LearningRate::Fixed(lr) => json!(lr),
                    LearningRate::Find(_) => json!("find"),
                },
                "seed": t.seed,
                "split_seed": self.settings.split.seed,
                "test_fraction": self.settings.split.test_fraction,
                "validation_fraction": self.settings.split.validation_fraction,
            },
            "evaluation": {
                "trajectories": self.settings.evaluation.trajectories,
                "horizon_s": self.settings.evaluation.stability.horizon,
            },
        })
    }

    /// Every cell, numbered by position in this list.
    pub fn cells(&self) -> Vec<CellKey> {
        let mut cells = Vec::new();
        for &dataset_id in &self.datasets {
            for &units in &self.grid.units {
                for &layers in &self.grid.layers {
                    for &activation in &self.grid.activations {
                        cells.push(CellKey {
                            dataset_id,
                            spec: MlpSpec {
                                units,
                                layers,
                                activation,
                            },
                        });
                    }
                }
            }
        }
        cells
    }
}

fn known_fields(fields: &Map<String, Value>, prefix: &str, known: &[&str]) -> Result<()> {
    match fields.keys().find(|k| !known.contains(&k.as_str())) {
        Some(unknown) => Err(Error::invalid(
            format!("{prefix}{unknown}"),
            "unknown field",
        )),
        None => Ok(()),
    }
}

/// A non-empty list of distinct items.
fn distinct_list<T: PartialEq>(
    fields: &Map<String, Value>,
    name: &str,
    item: impl Fn(&Value, String) -> Result<T>,
) -> Result<Vec<T>> {
    let Some(value) = fields.get(name) else {
        return Err(Error::invalid(name, "missing"));
    };
    let Some(values) = value.as_array().filter(|a| !a.is_empty()) else {
        return Err(Error::invalid(name, "expected a non-empty list"));
    };
    let mut items: Vec<T> = Vec::with_capacity(values.len());
    for (i, v) in values.iter().enumerate() {
        let parsed = item(v, format!("{name}[{i}]"))?;
        if items.contains(&parsed) {
            return Err(Error::invalid(format!("{name}[{i}]"), "listed twice"));
        }
        items.push(parsed);
    }
    Ok(items)
}

fn bounded(v: &Value, field: String, max: u64) -> Result<usize> {
    match v.as_u64() {
        Some(n) if (1..=max).contains(&n) => Ok(n as usize),
        _ => Err(Error::invalid(
            field,
            format!("expected an integer in 1..={max}, got {v}"),
        )),
    }
}

fn parse_grid(grid: &Map<String, Value>) -> Result<Grid> {
    known_fields(grid, "grid.", &["units", "layers", "activations"])?;
    let prefixed = |e: Error| match e {
        Error::Invalid { field, reason } => Error::invalid(format!("grid.{field}"), reason),
        other => other,
    };
    let units = distinct_list(grid, "units", |v, f| bounded(v, f, MAX_UNITS)).map_err(prefixed)?;
    let layers =
        distinct_list(grid, "layers", |v, f| bounded(v, f, MAX_LAYERS)).map_err(prefixed)?;
    let activations = distinct_list(grid, "activations", |v, f| match v.as_str() {
        Some(s) => s
            .parse::<Activation>()
            .map_err(|e| Error::invalid(f, e.to_string())),
        None => Err(Error::invalid(f, "expected \"relu\" or \"softplus\"")),
    })
    .map_err(prefixed)?;
    Ok(Grid {
        units,
        layers,
        activations,
    })
}

/// The paper's training settings unless overridden, field by field.
fn parse_training(t: &Map<String, Value>) -> Result<CellSettings> {
    const KNOWN: [&str; 12] = [
        "batch_size",
        "max_epochs",
        "early_stopping_patience",
        "plateau_patience",
        "plateau_factor",
        "plateau_min_delta",
        "early_stopping_min_delta",
        "learning_rate",
        "seed",
        "split_seed",
        "test_fraction",
        "validation_fraction",
    ];
    known_fields(t, "training.", &KNOWN)?;
    let mut training = TrainSettings::default();
    let mut split = SplitSpec::default();
    let count = |name: &str, default: usize, max: u64| -> Result<usize> {
        t.get(name)
            .map_or(Ok(default), |v| bounded(v, format!("training.{name}"), max))
    };
    let fraction = |name: &str, default: f64| -> Result<f64> {
        t.get(name).map_or(Ok(default), |v| {
            v.as_f64()
                .ok_or_else(|| Error::invalid(format!("training.{name}"), "expected a number"))
        })
    };
    let seed = |name: &str| -> Result<u64> {
        t.get(name).map_or(Ok(0), |v| {
            v.as_u64().ok_or_else(|| {
                Error::invalid(
                    format!("training.{name}"),
                    format!("expected a non-negative integer, got {v}"),
                )
            })
        })
    };
    training.batch_size = count("batch_size", training.batch_size, 1 << 20)?;
    training.max_epochs = count("max_epochs", training.max_epochs, 10_000)?;
    training.early_stopping_patience = count(
        "early_stopping_patience",
        training.early_stopping_patience,
        1000,
    )?;
    training.plateau_patience = count("plateau_patience", training.plateau_patience, 1000)?;
    training.plateau_factor = fraction("plateau_factor", training.plateau_factor)?;
    training.plateau_min_delta = fraction("plateau_min_delta", training.plateau_min_delta)?;
    training.early_stopping_min_delta = fraction(
        "early_stopping_min_delta",
        training.early_stopping_min_delta,
    )?;
    training.learning_rate = match t.get("learning_rate") {
        None => training.learning_rate,
        Some(Value::String(s)) if s == "find" => LearningRate::Find(LrFinderSettings::default()),
        Some(v) => LearningRate::Fixed(v.as_f64().ok_or_else(|| {
            Error::invalid(
                "training.learning_rate",
                format!("expected a number or \"find\", got {v}"),
            )
        })?),
    };
    training.seed = seed("seed")?;
    split.seed = seed("split_seed")?;
    split.test_fraction = fraction("test_fraction", split.test_fraction)?;
    split.validation_fraction = fraction("validation_fraction", split.validation_fraction)?;
    let named = |e: fleet_types::Error| match e {
        fleet_types::Error::Setting { field, reason } => {
            Error::invalid(format!("training.{field}"), reason)
        }
        other => Error::invalid("training", other.to_string()),
    };
    training.validate().map_err(named)?;
    split.validate().map_err(named)?;
    Ok(CellSettings {
        training,
        split,
        evaluation: EvaluationSettings::default(),
    })
}

/// Algorithm 1's N and the stability horizon; the rest keeps the paper's protocol.
fn parse_evaluation(e: &Map<String, Value>) -> Result<EvaluationSettings> {
    known_fields(e, "evaluation.", &["trajectories", "horizon_s"])?;
    let mut settings = EvaluationSettings::default();
    if let Some(v) = e.get("trajectories") {
        settings.trajectories = bounded(v, "evaluation.trajectories".into(), 100_000)?;
    }
    if let Some(v) = e.get("horizon_s") {
        settings.stability.horizon =
            v.as_f64()
                .filter(|h| *h > 0.0 && *h <= 3600.0)
                .ok_or_else(|| {
                    Error::invalid(
                        "evaluation.horizon_s",
                        format!("expected a number of seconds in (0, 3600], got {v}"),
                    )
                })?;
    }
    Ok(settings)
}

/// Parses a spec stored by [`create`]; it was validated then, so any error is corruption.
pub fn stored_spec(text: &str) -> Result<SweepSpec> {
    SweepSpec::from_json(text.as_bytes())
        .map_err(|e| Error::Internal(format!("stored sweep spec is unreadable: {e}")))
}

/// The oldest sweep (not cancelled) stored with exactly this spec (see `dataset::find`).
pub async fn find(db: &Db, spec: &SweepSpec) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM sweeps WHERE spec = ? AND state != 'cancelled' ORDER BY id LIMIT 1",
    )
    .bind(spec.to_json().to_string())
    .fetch_optional(&db.read)
    .await?)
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
    .bind(spec.to_json().to_string())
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
    #[schema(value_type = Object)]
    pub grid: Value,
    #[schema(value_type = Object)]
    pub training: Value,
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
            let spec: Value =
                serde_json::from_str(&row.spec).map_err(|e| Error::Internal(e.to_string()))?;
            Ok(SweepView {
                id: row.id,
                name: row.name,
                state: row.state,
                priority: row.priority,
                created_at: row.created_at,
                finished_at: row.finished_at,
                datasets: serde_json::from_value(spec["datasets"].clone())
                    .map_err(|e| Error::Internal(e.to_string()))?,
                grid: spec["grid"].clone(),
                training: spec["training"].clone(),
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
}

/// Every cell of the sweep, by index, with what it measured.
pub async fn outcomes(db: &Db, sweep_id: i64) -> Result<Vec<CellOutcome>> {
    Ok(sqlx::query_as(
        "SELECT c.dataset_id, c.epochs, c.units, c.layers, c.activation, c.report, c.evaluation, \
         (SELECT (t.finished_at - t.started_at) / 1e3 FROM training_jobs t \
          WHERE t.sweep_id = c.sweep_id AND t.cell = c.idx AND t.kind = 'train' AND t.state = 'done') AS training_s, \
         (SELECT (t.finished_at - t.started_at) / 1e3 FROM training_jobs t \
          WHERE t.sweep_id = c.sweep_id AND t.cell = c.idx AND t.kind = 'evaluate' AND t.state = 'done') AS evaluation_s \
         FROM cells c WHERE c.sweep_id = ? ORDER BY c.idx",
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

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(body: &str) -> String {
        match SweepSpec::from_json(body.as_bytes()) {
            Err(Error::Invalid { field, .. }) => field,
            other => panic!("{body}: expected a field error, got {other:?}"),
        }
    }

    const GRID: &str =
        r#""grid":{"units":[32,64],"layers":[1,2],"activations":["relu","softplus"]}"#;

    #[test]
    fn defaults_fill_a_minimal_spec_and_round_trip() {
        let spec =
            SweepSpec::from_json(format!(r#"{{"datasets":[1,2],{GRID}}}"#).as_bytes()).unwrap();
        assert_eq!(spec.settings.training, TrainSettings::default());
        assert_eq!(spec.settings.split, SplitSpec::default());
        let cells = spec.cells();
        assert_eq!(cells.len(), 16);
        assert_eq!(cells[0].dataset_id, 1);
        assert_eq!(cells[8].dataset_id, 2);
        assert_eq!(cells[1].spec.activation, Activation::Softplus);
        let again = SweepSpec::from_json(spec.to_json().to_string().as_bytes()).unwrap();
        assert_eq!(again, spec);
        let fixed = SweepSpec::from_json(
            format!(
                r#"{{"datasets":[1],{GRID},"training":{{"learning_rate":0.001,"max_epochs":3}}}}"#
            )
            .as_bytes(),
        )
        .unwrap();
        assert_eq!(
            fixed.settings.training.learning_rate,
            LearningRate::Fixed(0.001)
        );
        assert_eq!(
            SweepSpec::from_json(fixed.to_json().to_string().as_bytes()).unwrap(),
            fixed
        );
    }

    #[test]
    fn bad_specs_name_their_field() {
        assert_eq!(field_of(&format!(r#"{{{GRID}}}"#)), "datasets");
        assert_eq!(
            field_of(&format!(r#"{{"datasets":[],{GRID}}}"#)),
            "datasets"
        );
        assert_eq!(
            field_of(&format!(r#"{{"datasets":[1,1],{GRID}}}"#)),
            "datasets[1]"
        );
        assert_eq!(
            field_of(&format!(r#"{{"datasets":["a"],{GRID}}}"#)),
            "datasets[0]"
        );
        assert_eq!(field_of(r#"{"datasets":[1]}"#), "grid");
        assert_eq!(
            field_of(
                r#"{"datasets":[1],"grid":{"units":[0],"layers":[1],"activations":["relu"]}}"#
            ),
            "grid.units[0]"
        );
        assert_eq!(
            field_of(
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[99],"activations":["relu"]}}"#
            ),
            "grid.layers[0]"
        );
        assert_eq!(
            field_of(
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1],"activations":["tanh"]}}"#
            ),
            "grid.activations[0]"
        );
        assert_eq!(
            field_of(r#"{"datasets":[1],"grid":{"units":[5],"layers":[1]}}"#),
            "grid.activations"
        );
        assert_eq!(
            field_of(
                r#"{"datasets":[1],"grid":{"units":[5],"layers":[1],"activations":["relu"],"x":1}}"#
            ),
            "grid.x"
        );
        let t = |training: &str| {
            field_of(&format!(
                r#"{{"datasets":[1],{GRID},"training":{training}}}"#
            ))
        };
        assert_eq!(t(r#"{"batch_size":0}"#), "training.batch_size");
        assert_eq!(t(r#"{"learning_rate":-1}"#), "training.learning_rate");
        assert_eq!(t(r#"{"learning_rate":"fast"}"#), "training.learning_rate");
        assert_eq!(t(r#"{"plateau_factor":2}"#), "training.plateau_factor");
        assert_eq!(t(r#"{"test_fraction":1.5}"#), "training.test_fraction");
        assert_eq!(t(r#"{"epochs":5}"#), "training.epochs");
        assert_eq!(t("3"), "training");
        assert_eq!(
            field_of(&format!(r#"{{"datasets":[1],{GRID},"colour":1}}"#)),
            "colour"
        );
        assert_eq!(field_of("[1]"), "body");
    }
}
