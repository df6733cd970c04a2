//! A dataset: M initial states drawn reproducibly from a seed, solved for one objective,
//! queued as small jobs and collected into shards.

use crate::store::{Db, INSERT_CHUNK, now_ms, value_rows};
use crate::{Error, Result};
use serde::Serialize;
use serde_json::{Map, Value, json};
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};
use std::collections::HashMap;
use worker::dynamics::{NX, State};
use worker::ocp::Objective;
use worker::state_space::{STATE_NAMES, StateSpace};

pub const MAX_NODES: u64 = 500;
pub const MAX_SHARD_SIZE: u64 = 50_000;
pub const MAX_JOB_SIZE: u64 = 1_000;
const DEFAULT_SHARD_SIZE: u64 = 1_000;
/// Each job costs a lease and a submission round trip; 8 trajectories amortise them well
/// (see `coordinator bench-ingest --job-size`) while keeping a lost job cheap to redo.
const DEFAULT_JOB_SIZE: u64 = 8;

/// The fields of a dataset spec (the creation body adds `priority`, which is not part of
/// the spec: it can change).
pub const FIELDS: [&str; 8] = [
    "objective",
    "trajectories",
    "nodes",
    "seed",
    "bounds",
    "target",
    "shard_size",
    "job_size",
];

/// A validated dataset request, every default filled in.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    pub objective: Objective,
    /// M.
    pub trajectories: u64,
    /// K; each trajectory has 2K−1 grid points.
    pub nodes: u32,
    pub seed: u64,
    pub bounds: StateSpace,
    pub target: State,
    pub shard_size: u64,
    pub job_size: u64,
}

impl DatasetSpec {
    /// Parses and validates a JSON request body; the error names the first bad field.
    pub fn from_json(body: &[u8], max_trajectories: u64) -> Result<Self> {
        let value: Value = serde_json::from_slice(body)
            .map_err(|e| Error::invalid("body", format!("not valid JSON: {e}")))?;
        let Value::Object(fields) = value else {
            return Err(Error::invalid("body", "expected a JSON object"));
        };
        if let Some(unknown) = fields.keys().find(|k| !FIELDS.contains(&k.as_str())) {
            return Err(Error::invalid(unknown.as_str(), "unknown field"));
        }
        let objective = match fields.get("objective") {
            None => return Err(Error::invalid("objective", "missing")),
            Some(Value::String(s)) => s.parse::<Objective>()?,
            Some(_) => return Err(Error::invalid("objective", "expected \"qoc\" or \"toc\"")),
        };
        let trajectories = integer(&fields, "trajectories", None, 1, max_trajectories)?;
        let nodes = integer(&fields, "nodes", None, 3, MAX_NODES)? as u32;
        let seed = integer(&fields, "seed", None, 0, u64::MAX)?;
        let shard_size = integer(
            &fields,
            "shard_size",
            Some(DEFAULT_SHARD_SIZE),
            1,
            MAX_SHARD_SIZE,
        )?;
        // A job never spans two shards, so a larger one could not be made: refused when asked
        // for, and the default shrinks to a small shard.
        let job_size = integer(
            &fields,
            "job_size",
            Some(DEFAULT_JOB_SIZE.min(shard_size)),
            1,
            MAX_JOB_SIZE.min(shard_size),
        )?;
        let bounds = parse_bounds(fields.get("bounds"))?;
        let target = parse_target(fields.get("target"))?;
        if !bounds.contains(&target) {
            let i = (0..NX)
                .find(|&i| !(bounds.lower[i] <= target[i] && target[i] <= bounds.upper[i]))
                .unwrap_or(0);
            return Err(Error::invalid(
                format!("target.{}", STATE_NAMES[i]),
                format!(
                    "{} lies outside the bounds [{}, {}]",
                    target[i], bounds.lower[i], bounds.upper[i]
                ),
            ));
        }
        Ok(Self {
            objective,
            trajectories,
            nodes,
            seed,
            bounds,
            target,
            shard_size,
            job_size,
        })
    }

    /// The same JSON shape the API accepts, with defaults made explicit.
    pub fn to_json(&self) -> Value {
        let named = |f: &dyn Fn(usize) -> Value| -> Map<String, Value> {
            (0..NX).map(|i| (STATE_NAMES[i].to_owned(), f(i))).collect()
        };
        json!({
            "objective": self.objective.to_string(),
            "trajectories": self.trajectories,
            "nodes": self.nodes,
            "seed": self.seed,
            "bounds": named(&|i| json!([self.bounds.lower[i], self.bounds.upper[i]])),
            "target": named(&|i| json!(self.target[i])),
            "shard_size": self.shard_size,
            "job_size": self.job_size,
        })
    }

    pub fn shards(&self) -> u64 {
        self.trajectories.div_ceil(self.shard_size)
    }

    /// Grid points per trajectory, 2K−1.
    pub fn points(&self) -> usize {
        2 * self.nodes as usize - 1
    }
}

fn integer(
    fields: &Map<String, Value>,
    name: &str,
    default: Option<u64>,
    min: u64,
    max: u64,
) -> Result<u64> {
    let value = match (fields.get(name), default) {
        (None, Some(d)) => return Ok(d),
        (None, None) => return Err(Error::invalid(name, "missing")),
        (Some(v), _) => v,
    };
    let n = value.as_u64().ok_or_else(|| {
        Error::invalid(
            name,
            format!("expected a non-negative integer, got {value}"),
        )
    })?;
    if n < min || n > max {
        return Err(Error::invalid(
            name,
            format!("{n} is outside {min}..={max}"),
        ));
    }
    Ok(n)
}

fn number(value: &Value, field: &str) -> Result<f64> {
    value
        .as_f64()
        .ok_or_else(|| Error::invalid(field, format!("expected a number, got {value}")))
}

/// Named per-variable overrides of a default, e.g. `{"x": [-5, 5]}`.
fn named_fields<'a>(value: Option<&'a Value>, field: &str) -> Result<Vec<(usize, &'a Value)>> {
    let Some(value) = value else {
        return Ok(Vec::new());
    };
    let Value::Object(map) = value else {
        return Err(Error::invalid(
            field,
            format!("expected an object keyed by {}", STATE_NAMES.join(", ")),
        ));
    };
    map.iter()
        .map(|(k, v)| {
            STATE_NAMES
                .iter()
                .position(|n| n == k)
                .map(|i| (i, v))
                .ok_or_else(|| Error::invalid(format!("{field}.{k}"), "unknown state variable"))
        })
        .collect()
}

fn parse_bounds(value: Option<&Value>) -> Result<StateSpace> {
    let paper = StateSpace::paper();
    let (mut lower, mut upper) = (paper.lower, paper.upper);
    for (i, v) in named_fields(value, "bounds")? {
        let field = format!("bounds.{}", STATE_NAMES[i]);
        match v.as_array().map(Vec::as_slice) {
            Some([lo, hi]) => {
                lower[i] = number(lo, &field)?;
                upper[i] = number(hi, &field)?;
            }
            _ => return Err(Error::invalid(field, "expected [lower, upper]")),
        }
    }
    let theta_max = worker::dynamics::QuadcopterParams::default().theta_max;
    // Far beyond the paper's box (±10 m, ±5 m/s), yet every sample, grid and cost stays a
    // sensible finite number; θ cannot start outside the path constraint |θ| ≤ θmax, or the
    // problem has no feasible point at t = 0.
    let limits = [1e3, 1e2, 1e3, 1e2, theta_max];
    for i in 0..NX {
        if lower[i] < -limits[i] || upper[i] > limits[i] {
            return Err(Error::invalid(
                format!("bounds.{}", STATE_NAMES[i]),
                format!(
                    "[{}, {}] reaches beyond ±{}{}",
                    lower[i],
                    upper[i],
                    limits[i],
                    if i == worker::dynamics::idx::THETA {
                        " rad, the pitch limit of the dynamics"
                    } else {
                        ""
                    }
                ),
            ));
        }
    }
    Ok(StateSpace::new(lower, upper)?)
}

fn parse_target(value: Option<&Value>) -> Result<State> {
    let mut target = [0.0; NX];
    for (i, v) in named_fields(value, "target")? {
        let field = format!("target.{}", STATE_NAMES[i]);
        target[i] = number(v, &field)?;
        if !target[i].is_finite() {
            return Err(Error::invalid(field, "must be finite"));
        }
    }
    Ok(target)
}

/// Parses a spec stored by [`create`]; it was validated then, so any error is corruption.
pub fn stored_spec(text: &str) -> Result<DatasetSpec> {
    DatasetSpec::from_json(text.as_bytes(), u64::MAX)
        .map_err(|e| Error::Internal(format!("stored dataset spec is unreadable: {e}")))
}

/// The oldest dataset (not cancelled) stored with exactly this spec: specs are stored as
/// one serialisation of the validated request, so equal requests find each other.
pub async fn find(db: &Db, spec: &DatasetSpec) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM datasets WHERE spec = ? AND state != 'cancelled' ORDER BY id LIMIT 1",
    )
    .bind(spec.to_json().to_string())
    .fetch_optional(&db.read)
    .await?)
}

/// Creates the dataset with its shards, jobs and initial states in one transaction, so a
/// failure leaves nothing behind.
pub async fn create(db: &Db, spec: &DatasetSpec) -> Result<i64> {
    let mut tx = db.write.begin().await?;
    let id = create_in(&mut tx, spec, 0).await?;
    tx.commit().await?;
    Ok(id)
}

/// [`create`] inside the caller's transaction (which can then record an idempotency key
/// with it), at a queue priority.
pub async fn create_in(
    tx: &mut Transaction<'_, Sqlite>,
    spec: &DatasetSpec,
    priority: i64,
) -> Result<i64> {
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO datasets (spec, trajectories, shards, state, created_at, priority) \
         VALUES (?, ?, ?, 'running', ?, ?) RETURNING id",
    )
    .bind(spec.to_json().to_string())
    .bind(spec.trajectories as i64)
    .bind(spec.shards() as i64)
    .bind(now_ms())
    .bind(priority)
    .fetch_one(&mut **tx)
    .await?;

    let mut shard_rows = Vec::new();
    let mut job_rows = Vec::new();
    for shard in 0..spec.shards() {
        let first = shard * spec.shard_size;
        let count = spec.shard_size.min(spec.trajectories - first);
        shard_rows.push([shard, first, count]);
        let mut job_first = first;
        while job_first < first + count {
            let n = spec.job_size.min(first + count - job_first);
            job_rows.push([shard, job_first, n]);
            job_first += n;
        }
    }
    crate::shard::create(tx, id, &shard_rows).await?;
    crate::solver_queue::enqueue(tx, id, &job_rows).await?;
    // The sampler is a stream, so even a million states never sit in memory at once.
    let mut states = spec
        .bounds
        .sampler(spec.seed)
        .take(spec.trajectories as usize)
        .enumerate();
    loop {
        let chunk: Vec<(usize, State)> = states.by_ref().take(INSERT_CHUNK).collect();
        if chunk.is_empty() {
            break;
        }
        let sql = format!(
            "INSERT INTO initial_states (dataset_id, id, x, vx, z, vz, theta) VALUES {}",
            value_rows(chunk.len(), 7)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (i, x0) in &chunk {
            q = q.bind(id).bind(*i as i64);
            for v in x0 {
                q = q.bind(*v);
            }
        }
        q.execute(&mut **tx).await?;
    }
    Ok(id)
}

#[derive(Debug, Clone, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Progress {
    pub total: i64,
    /// Converged trajectories stored.
    pub done: i64,
    /// Trajectories recorded with a non-converged status (solver or job failure).
    pub failed: i64,
    pub leased: i64,
    pub queued: i64,
    pub cancelled: i64,
    /// Trajectories recorded per second over the last minute.
    pub trajectories_per_second: f64,
    pub eta_seconds: Option<f64>,
    pub shards_total: i64,
    pub shards_sealed: i64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct DatasetView {
    pub id: i64,
    /// `running`, `completed` or `cancelled`.
    pub state: String,
    /// Queue priority: higher first, oldest first within a priority.
    pub priority: i64,
    /// The validated spec, every default filled in (the request's shape, `priority` aside).
    #[schema(value_type = Object)]
    pub spec: Value,
    pub created_at_ms: i64,
    pub first_done_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    pub progress: Progress,
}

const RATE_WINDOW_MS: i64 = 60_000;

#[derive(sqlx::FromRow)]
struct DatasetRow {
    id: i64,
    spec: String,
    state: String,
    priority: i64,
    trajectories: i64,
    shards: i64,
    converged: i64,
    failed: i64,
    created_at: i64,
    first_done_at: Option<i64>,
    finished_at: Option<i64>,
}

pub async fn view(db: &Db, id: i64) -> Result<DatasetView> {
    views_between(db, id, id)
        .await?
        .pop()
        .ok_or_else(|| Error::NotFound(format!("dataset {id}")))
}

pub async fn list(db: &Db) -> Result<Vec<DatasetView>> {
    Ok(list_page(db, i64::MAX, 0).await?.1)
}

/// The total count and one page of datasets, oldest first.
pub async fn list_page(db: &Db, limit: i64, offset: i64) -> Result<(i64, Vec<DatasetView>)> {
    let (total, range) = crate::store::page_range(db, "datasets", limit, offset).await?;
    Ok(match range {
        Some((first, last)) => (total, views_between(db, first, last).await?),
        None => (total, Vec::new()),
    })
}

/// The views of the datasets with ids in `first..=last`, by id, in three queries whatever
/// their number and one per dataset still running or just finished: the dashboard's event
/// stream lists every dataset each second.
async fn views_between(db: &Db, first: i64, last: i64) -> Result<Vec<DatasetView>> {
    let rows: Vec<DatasetRow> = sqlx::query_as(
        "SELECT id, spec, state, priority, trajectories, shards, converged, failed, created_at, \
         first_done_at, finished_at FROM datasets WHERE id BETWEEN ? AND ? ORDER BY id",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?;
    let jobs: HashMap<(i64, String), i64> = sqlx::query_as(
        "SELECT dataset_id, state, SUM(trajectories) FROM jobs WHERE dataset_id BETWEEN ? AND ? \
         GROUP BY dataset_id, state",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?
    .into_iter()
    .map(|(d, state, n): (i64, String, i64)| ((d, state), n))
    .collect();
    let now = now_ms();
    // Per dataset, so that results_by_time serves (dataset_id, done_at) as one range: grouped
    // over an id range it would read every result of those datasets. Datasets finished
    // before the window have no result in it.
    let mut recent: HashMap<i64, i64> = HashMap::new();
    for row in rows
        .iter()
        .filter(|r| r.finished_at.is_none_or(|t| t > now - RATE_WINDOW_MS))
    {
        let n: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM results WHERE dataset_id = ? AND done_at > ?")
                .bind(row.id)
                .bind(now - RATE_WINDOW_MS)
                .fetch_one(&db.read)
                .await?;
        recent.insert(row.id, n);
    }
    let sealed: HashMap<i64, i64> = sqlx::query_as(
        "SELECT dataset_id, COUNT(*) FROM shards WHERE dataset_id BETWEEN ? AND ? \
         AND sealed_at IS NOT NULL GROUP BY dataset_id",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?
    .into_iter()
    .collect();
    rows.into_iter()
        .map(|row| {
            let count = |s: &str| jobs.get(&(row.id, s.to_owned())).copied().unwrap_or(0);
            // A dataset younger than the window would otherwise report a rate that is too low.
            let window_ms = row
                .first_done_at
                .map_or(RATE_WINDOW_MS, |t| (now - t).clamp(1_000, RATE_WINDOW_MS));
            let rate = recent.get(&row.id).copied().unwrap_or(0) as f64 * 1000.0 / window_ms as f64;
            let (queued, leased) = (count("queued"), count("leased"));
            let eta_seconds =
                (row.state == "running" && rate > 0.0).then(|| (queued + leased) as f64 / rate);
            Ok(DatasetView {
                id: row.id,
                priority: row.priority,
                spec: serde_json::from_str(&row.spec)
                    .map_err(|e| Error::Internal(e.to_string()))?,
                created_at_ms: row.created_at,
                first_done_at_ms: row.first_done_at,
                finished_at_ms: row.finished_at,
                progress: Progress {
                    total: row.trajectories,
                    done: row.converged,
                    failed: row.failed,
                    leased,
                    queued,
                    cancelled: count("cancelled"),
                    trajectories_per_second: rate,
                    eta_seconds,
                    shards_total: row.shards,
                    shards_sealed: sealed.get(&row.id).copied().unwrap_or(0),
                },
                state: row.state,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field_of(body: &str) -> String {
        match DatasetSpec::from_json(body.as_bytes(), 1000) {
            Err(Error::Invalid { field, .. }) => field,
            other => panic!("{body}: expected a field error, got {other:?}"),
        }
    }

    #[test]
    fn defaults_fill_a_minimal_spec_and_round_trip() {
        let spec = DatasetSpec::from_json(
            br#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":1}"#,
            1000,
        )
        .unwrap();
        assert_eq!(spec.bounds, StateSpace::paper());
        assert_eq!(spec.target, [0.0; NX]);
        assert_eq!(
            (spec.shard_size, spec.job_size, spec.points()),
            (1000, 8, 59)
        );
        let again = DatasetSpec::from_json(spec.to_json().to_string().as_bytes(), 1000).unwrap();
        assert_eq!(again, spec);
    }

    #[test]
    fn bad_specs_name_their_field() {
        let base = r#""objective":"qoc","trajectories":10,"nodes":30,"seed":1"#;
        assert_eq!(
            field_of(r#"{"trajectories":10,"nodes":30,"seed":1}"#),
            "objective"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","nodes":30,"seed":1}"#),
            "trajectories"
        );
        assert_eq!(
            field_of(r#"{"objective":"lqr","trajectories":10,"nodes":30,"seed":1}"#),
            "objective"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","trajectories":0,"nodes":30,"seed":1}"#),
            "trajectories"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","trajectories":1001,"nodes":30,"seed":1}"#),
            "trajectories"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","trajectories":"10","nodes":30,"seed":1}"#),
            "trajectories"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","trajectories":10,"nodes":2,"seed":1}"#),
            "nodes"
        );
        assert_eq!(
            field_of(r#"{"objective":"qoc","trajectories":10,"nodes":30,"seed":-1}"#),
            "seed"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"bounds":{{"z":[3,-3]}}}}"#)),
            "bounds.z"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"bounds":{{"z":[3]}}}}"#)),
            "bounds.z"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"bounds":{{"q":[0,1]}}}}"#)),
            "bounds.q"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"target":{{"vx":9}}}}"#)),
            "target.vx"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"target":{{"vx":"0"}}}}"#)),
            "target.vx"
        );
        assert_eq!(
            field_of(&format!(r#"{{{base},"shard_size":0}}"#)),
            "shard_size"
        );
        assert_eq!(field_of(&format!(r#"{{{base},"colour":1}}"#)), "colour");
        assert_eq!(field_of("[1]"), "body");
        assert_eq!(field_of("{"), "body");
    }
}
