//! Shards: contiguous runs of a dataset's trajectories. Converged grids are appended to a
//! per-shard staging file as they arrive (in any order); when every trajectory of the
//! shard is done or failed, the shard is sealed into two Parquet files (see
//! docs/CONTRACTS.md) ordered by trajectory, written to `*.tmp`, fsynced and renamed.

use crate::paths;
use crate::store::now_ms;
use crate::{Coordinator, Error, Result};
use arrow_array::{ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde::Serialize;
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{FileExt, MetadataExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::sync::mpsc;
use worker::problem::{Goal, Problem};

/// Rows per Parquet row group, which bounds the writer's memory whatever the shard size.
const ROW_GROUP_ROWS: usize = 64 * 1024;

/// A converged grid as staged: per point t, the nx states and the nu controls, each a
/// little-endian f64 (`x`, `u` row-major, as the fleet sends them).
pub fn encode_grid(t: &[f64], x: &[f64], u: &[f64], nx: usize, nu: usize) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(t.len() * (1 + nx + nu) * 8);
    for (j, tj) in t.iter().enumerate() {
        let values = std::iter::once(tj)
            .chain(&x[nx * j..nx * (j + 1)])
            .chain(&u[nu * j..nu * (j + 1)]);
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

/// Open staging files of the shards being filled, owned by the ingest writer.
#[derive(Default)]
pub struct StagingFiles {
    open: HashMap<(i64, i64), (File, u64)>,
    dirty: Vec<(i64, i64)>,
    /// Each file the current batch appended to, and its length before the batch: a batch
    /// that is not recorded (the disk filled, the commit failed) is cut off again, so its
    /// bytes neither take space nor shift the offsets of the next.
    marks: HashMap<(i64, i64), (PathBuf, u64)>,
}

/// Enough open files for the shards a queue drained in order keeps in flight.
const MAX_OPEN_STAGING: usize = 32;

impl StagingFiles {
    /// Appends a record; returns its offset.
    pub fn append(
        &mut self,
        data_dir: &Path,
        dataset_id: i64,
        index: i64,
        record: &[u8],
    ) -> Result<i64> {
        let key = (dataset_id, index);
        // Once per batch, check that a kept file is still the shard's: sealing removes it,
        // and a rerun of the shard's failed jobs then stages into a new one.
        let stale = !self.dirty.contains(&key)
            && self
                .open
                .get(&key)
                .is_some_and(|(file, _)| !file.metadata().is_ok_and(|m| m.nlink() > 0));
        if stale {
            self.open.remove(&key);
        }
        if !self.open.contains_key(&key) {
            if self.open.len() >= MAX_OPEN_STAGING {
                self.sync()?;
                self.open.clear();
            }
            let path = paths::staging(data_dir, dataset_id, index);
            let dir = paths::dataset_dir(data_dir, dataset_id);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            let file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(|e| Error::io(&path, e))?;
            // Bytes of a batch whose commit never happened may sit at the end: they are
            // simply never referenced.
            let len = file.metadata().map_err(|e| Error::io(&path, e))?.len();
            self.open.insert(key, (file, len));
        }
        let (file, len) = self.open.get_mut(&key).expect("inserted above");
        let path = paths::staging(data_dir, dataset_id, index);
        self.marks
            .entry(key)
            .or_insert_with(|| (path.clone(), *len));
        file.write_all(record).map_err(|e| Error::io(&path, e))?;
        let offset = *len;
        *len += record.len() as u64;
        if !self.dirty.contains(&key) {
            self.dirty.push(key);
        }
        Ok(offset as i64)
    }

    pub fn sync(&mut self) -> Result<()> {
        for key in self.dirty.drain(..) {
            if let (Some((file, _)), Some((path, _))) = (self.open.get(&key), self.marks.get(&key))
            {
                file.sync_data().map_err(|e| Error::io(path, e))?;
            }
        }
        Ok(())
    }

    /// The batch's records are referenced by a commit now: they stay.
    pub fn settle(&mut self) {
        self.marks.clear();
    }

    /// Cuts every file the batch appended to back to its length before it (a record half
    /// written when the disk filled included), and forgets the open files, so the next
    /// batch reopens them at their true length. Nothing committed points past the marks.
    pub fn rollback(&mut self) {
        self.dirty.clear();
        for (key, (path, len)) in self.marks.drain() {
            self.open.remove(&key);
            let cut = OpenOptions::new()
                .write(true)
                .open(&path)
                .and_then(|f| f.set_len(len));
            if let Err(e) = cut
                && e.kind() != std::io::ErrorKind::NotFound
            {
                tracing::warn!(path = %path.display(), error = %e, "could not cut an unrecorded batch off a staging file; its bytes stay unreferenced");
            }
        }
    }

    pub fn close(&mut self, dataset_id: i64, index: i64) {
        self.open.remove(&(dataset_id, index));
    }
}

/// Hands completed shards to the sealing task.
#[derive(Debug, Clone)]
pub struct Sealer {
    queue: mpsc::UnboundedSender<(i64, i64)>,
}

impl Sealer {
    pub fn channel() -> (Self, mpsc::UnboundedReceiver<(i64, i64)>) {
        let (queue, rx) = mpsc::unbounded_channel();
        (Self { queue }, rx)
    }

    pub fn seal(&self, dataset_id: i64, index: i64) {
        // Only fails once the sealing task is gone at shutdown; start-up reseals.
        let _ = self.queue.send((dataset_id, index));
    }
}

/// How long a shard whose sealing failed (a full disk, most likely) waits for another try.
const SEAL_RETRY: std::time::Duration = std::time::Duration::from_secs(1);

/// Seals shards as they complete. A shard whose sealing fails is tried again every
/// [`SEAL_RETRY`] until it succeeds, so that a disk that filled and was freed again needs no
/// restart; each try starts from the database and the staging file, which a failure leaves
/// as they were.
pub async fn run_sealer(c: Arc<Coordinator>, mut rx: mpsc::UnboundedReceiver<(i64, i64)>) {
    use std::collections::BTreeSet;
    // Waiting for another try, and (to log each once, not once a second) failing still.
    let (mut waiting, mut failing) = (BTreeSet::new(), BTreeSet::new());
    loop {
        let shards: Vec<(i64, i64)> = tokio::select! {
            next = rx.recv() => match next {
                Some(shard) => vec![shard],
                None => return,
            },
            _ = tokio::time::sleep(SEAL_RETRY), if !waiting.is_empty() => {
                std::mem::take(&mut waiting).into_iter().collect()
            }
        };
        for shard in shards {
            let (dataset_id, index) = shard;
            match seal(&c, dataset_id, index).await {
                Ok(()) => {
                    if failing.remove(&shard) {
                        tracing::info!(
                            dataset_id,
                            index,
                            "a shard that failed to seal is sealed now"
                        );
                    }
                }
                Err(e) => {
                    if e.is_storage_full() {
                        c.storage.note_full(&e);
                    }
                    if failing.insert(shard) {
                        tracing::error!(dataset_id, index, error = %e, "sealing a shard failed; it is tried again every second");
                    }
                    waiting.insert(shard);
                }
            }
        }
    }
}

/// Shards whose trajectories are all recorded but that were not sealed before the last
/// shutdown or crash.
pub async fn unsealed_complete(c: &Coordinator) -> Result<Vec<(i64, i64)>> {
    Ok(sqlx::query_as(
        "SELECT s.dataset_id, s.idx FROM shards s JOIN datasets d ON d.id = s.dataset_id \
         WHERE s.remaining = 0 AND s.sealed_at IS NULL AND d.state = 'running' ORDER BY s.dataset_id, s.idx",
    )
    .fetch_all(&c.db.read)
    .await?)
}

/// One trajectory of a shard as the sealing reads it back.
#[derive(sqlx::FromRow)]
struct Row {
    trajectory_id: i64,
    x0: Vec<u8>,
    goal: Option<Vec<u8>>,
    status: String,
    cost: Option<f64>,
    final_time: Option<f64>,
    iterations: i64,
    attempts: i64,
    solve_ms: Option<f64>,
    staging_offset: Option<i64>,
}

/// A row's task decoded: x0, and the goal (the fixed target where the problem has one).
struct Decoded {
    x0: Vec<f64>,
    goal: Vec<f64>,
}

pub async fn seal(c: &Coordinator, dataset_id: i64, index: i64) -> Result<()> {
    let shard: Option<(i64, i64, i64, Option<i64>, String)> = sqlx::query_as(
        "SELECT s.first_trajectory, s.trajectories, s.remaining, s.sealed_at, d.state FROM shards s \
         JOIN datasets d ON d.id = s.dataset_id WHERE s.dataset_id = ? AND s.idx = ?",
    )
    .bind(dataset_id)
    .bind(index)
    .fetch_optional(&c.db.read)
    .await?;
    let Some((first, count, remaining, sealed_at, state)) = shard else {
        return Err(Error::NotFound(format!(
            "shard {index} of dataset {dataset_id}"
        )));
    };
    if remaining > 0 || sealed_at.is_some() || state == "cancelled" {
        return Ok(());
    }
    let spec = c.spec(dataset_id).await?;
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT r.trajectory_id, i.x0, i.goal, r.status, r.cost, r.final_time, r.iterations, \
         r.attempts, r.solve_ms, r.staging_offset FROM results r JOIN tasks i \
         ON i.dataset_id = r.dataset_id AND i.id = r.trajectory_id \
         WHERE r.dataset_id = ? AND r.trajectory_id >= ? AND r.trajectory_id < ? ORDER BY r.trajectory_id",
    )
    .bind(dataset_id)
    .bind(first)
    .bind(first + count)
    .fetch_all(&c.db.read)
    .await?;
    if rows.len() as i64 != count {
        return Err(Error::Internal(format!(
            "shard {index} of dataset {dataset_id} has {} of {count} results",
            rows.len()
        )));
    }
    let layout = Layout::new(spec.problem()?, &spec.objective, spec.nodes as usize);
    let target = spec.target()?;
    let decoded = rows
        .iter()
        .map(|r| {
            let task = crate::store::StoredTask::decode(r.trajectory_id, &r.x0, r.goal.as_deref())?;
            let goal = task.goal.or_else(|| target.clone()).ok_or_else(|| {
                Error::Internal(format!(
                    "trajectory {} of a problem with sampled goals has no stored goal",
                    r.trajectory_id
                ))
            })?;
            Ok(Decoded { x0: task.x0, goal })
        })
        .collect::<Result<Vec<_>>>()?;
    let data_dir = c.config.data_dir.clone();
    let written = tokio::task::spawn_blocking(move || {
        write_shard(&data_dir, dataset_id, index, &layout, &rows, &decoded)
    })
    .await
    .map_err(|e| Error::Internal(format!("sealing task: {e}")))??;
    let mut tx = c.db.write.begin().await?;
    // Only if the shard is still complete: a rerun of its failed jobs may have reopened it
    // while the files were written; they are then rewritten when it completes again.
    let sealed = sqlx::query(
        "UPDATE shards SET sealed_at = ?, points_rows = ?, points_bytes = ?, trajectories_bytes = ? \
         WHERE dataset_id = ? AND idx = ? AND remaining = 0 AND sealed_at IS NULL",
    )
    .bind(now_ms())
    .bind(written.points_rows)
    .bind(written.points_bytes)
    .bind(written.trajectories_bytes)
    .bind(dataset_id)
    .bind(index)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    if sealed == 0 {
        tracing::info!(
            dataset_id,
            index,
            "shard reopened while sealing; it seals again when complete"
        );
        return Ok(());
    }
    sqlx::query(
        "UPDATE datasets SET state = 'completed', finished_at = ? WHERE id = ? AND state = 'running' \
         AND NOT EXISTS (SELECT 1 FROM shards WHERE dataset_id = ? AND sealed_at IS NULL)",
    )
    .bind(now_ms())
    .bind(dataset_id)
    .bind(dataset_id)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    let staging = paths::staging(&c.config.data_dir, dataset_id, index);
    if let Err(e) = std::fs::remove_file(&staging)
        && e.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!(path = %staging.display(), error = %e, "could not remove a sealed shard's staging file");
    }
    tracing::info!(
        dataset_id,
        index,
        rows = written.points_rows,
        "shard sealed"
    );
    Ok(())
}

struct Written {
    points_rows: i64,
    points_bytes: i64,
    trajectories_bytes: i64,
}

/// The columns of a dataset's shards (docs/CONTRACTS.md, "Shards"): the problem's state and
/// control names in its order, `goal_<state>` columns where its goals are sampled, and the
/// key-value metadata naming problem, objective and K.
#[derive(Debug, Clone)]
pub struct Layout {
    pub states: Vec<&'static str>,
    pub controls: Vec<&'static str>,
    /// Whether each trajectory has its own goal (columns `goal_<state>`).
    pub sampled: bool,
    /// Grid points per trajectory, 2K−1.
    pub points: usize,
    /// `problem`, `objective`, `nodes`.
    pub metadata: Vec<(&'static str, String)>,
}

impl Layout {
    pub fn new(problem: &dyn Problem, objective: &str, nodes: usize) -> Self {
        let names = |vars: &[worker::problem::Variable]| vars.iter().map(|v| v.name).collect();
        Self {
            states: names(&problem.spec().states),
            controls: names(&problem.spec().controls),
            sampled: matches!(problem.spec().goal, Goal::Sampled { .. }),
            points: 2 * nodes - 1,
            metadata: vec![
                ("problem", problem.name().to_owned()),
                ("objective", objective.to_owned()),
                ("nodes", nodes.to_string()),
            ],
        }
    }

    /// Values per grid point in a staging record: t, the states, the controls.
    fn point_values(&self) -> usize {
        1 + self.states.len() + self.controls.len()
    }

    /// `goal_<state>` per state where goals are sampled, none otherwise.
    pub fn goal_columns(&self) -> Vec<String> {
        if !self.sampled {
            return Vec::new();
        }
        self.states.iter().map(|s| format!("goal_{s}")).collect()
    }

    pub fn points_schema(&self) -> SchemaRef {
        let f64s = self
            .states
            .iter()
            .chain(&self.controls)
            .map(|s| s.to_string())
            .chain(self.goal_columns());
        let mut fields = vec![
            Field::new("trajectory_id", DataType::Int64, false),
            Field::new("point", DataType::Int32, false),
            Field::new("t", DataType::Float64, false),
        ];
        fields.extend(f64s.map(|name| Field::new(name, DataType::Float64, false)));
        Arc::new(Schema::new(fields))
    }

    pub fn trajectories_schema(&self) -> SchemaRef {
        let mut fields = vec![Field::new("trajectory_id", DataType::Int64, false)];
        let f64s = self
            .states
            .iter()
            .map(|s| format!("x0_{s}"))
            .chain(self.goal_columns());
        fields.extend(f64s.map(|name| Field::new(name, DataType::Float64, false)));
        fields.extend([
            Field::new("status", DataType::Utf8, false),
            Field::new("cost", DataType::Float64, false),
            Field::new("final_time", DataType::Float64, false),
            Field::new("iterations", DataType::Int32, false),
            Field::new("attempts", DataType::Int32, false),
            Field::new("solve_ms", DataType::Float64, false),
        ]);
        Arc::new(Schema::new(fields))
    }

    fn properties(&self) -> WriterProperties {
        let metadata = self
            .metadata
            .iter()
            .map(|(k, v)| KeyValue::new(k.to_string(), v.clone()))
            .collect();
        WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
            .set_key_value_metadata(Some(metadata))
            .build()
    }
}

fn write_shard(
    data_dir: &Path,
    dataset_id: i64,
    index: i64,
    layout: &Layout,
    rows: &[Row],
    tasks: &[Decoded],
) -> Result<Written> {
    let staging_file = paths::staging(data_dir, dataset_id, index);
    let staging = match File::open(&staging_file) {
        Ok(f) => Some(f),
        // A shard with no converged trajectory never created one.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(Error::io(&staging_file, e)),
    };
    // A shard without a converged trajectory staged nothing, so its directory may be new.
    let dir = paths::dataset_dir(data_dir, dataset_id);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let points_path = paths::shard(data_dir, dataset_id, index, "points");
    let (points, per_point) = (layout.points, layout.point_values());
    let goals = if layout.sampled {
        layout.states.len()
    } else {
        0
    };
    let schema = layout.points_schema();
    let points_rows = write_atomically(&points_path, &schema, layout, |writer| {
        let mut written = 0;
        let per_batch = (ROW_GROUP_ROWS / points).max(1);
        let mut record = vec![0u8; points * per_point * 8];
        for (chunk, chunk_tasks) in rows.chunks(per_batch).zip(tasks.chunks(per_batch)) {
            let mut columns: Vec<Vec<f64>> = (0..per_point + goals)
                .map(|_| Vec::with_capacity(chunk.len() * points))
                .collect();
            let (mut ids, mut point) = (Vec::new(), Vec::new());
            for (row, task) in chunk.iter().zip(chunk_tasks) {
                let Some(offset) = row.staging_offset else {
                    continue;
                };
                let file = staging
                    .as_ref()
                    .ok_or_else(|| Error::io(&staging_file, std::io::ErrorKind::NotFound.into()))?;
                file.read_exact_at(&mut record, offset as u64)
                    .map_err(|e| Error::io(&staging_file, e))?;
                for (j, values) in record.chunks_exact(per_point * 8).enumerate() {
                    ids.push(row.trajectory_id);
                    point.push(j as i32);
                    for (k, v) in values.chunks_exact(8).enumerate() {
                        columns[k].push(f64::from_le_bytes(v.try_into().expect("8 bytes")));
                    }
                    // The trajectory's goal on each of its rows: state ⊕ goal from one file.
                    for (k, g) in task.goal.iter().take(goals).enumerate() {
                        columns[per_point + k].push(*g);
                    }
                }
            }
            if ids.is_empty() {
                continue;
            }
            written += ids.len();
            let mut arrays: Vec<ArrayRef> = vec![
                Arc::new(Int64Array::from(ids)),
                Arc::new(Int32Array::from(point)),
            ];
            arrays.extend(
                columns
                    .into_iter()
                    .map(|c| Arc::new(Float64Array::from(c)) as ArrayRef),
            );
            writer.write(&RecordBatch::try_new(schema.clone(), arrays)?)?;
        }
        Ok(written)
    })?;
    let trajectories_path = paths::shard(data_dir, dataset_id, index, "trajectories");
    let schema = layout.trajectories_schema();
    let trajectories = write_atomically(&trajectories_path, &schema, layout, |writer| {
        let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
        let mut arrays: Vec<ArrayRef> = vec![Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| r.trajectory_id),
        ))];
        for k in 0..layout.states.len() {
            arrays.push(Arc::new(Float64Array::from_iter_values(
                tasks.iter().map(|t| t.x0[k]),
            )));
        }
        for k in 0..goals {
            arrays.push(Arc::new(Float64Array::from_iter_values(
                tasks.iter().map(|t| t.goal[k]),
            )));
        }
        arrays.extend([
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.status.as_str()),
            )) as ArrayRef,
            Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| nan(r.cost)),
            )),
            Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| nan(r.final_time)),
            )),
            Arc::new(Int32Array::from_iter_values(
                rows.iter().map(|r| r.iterations as i32),
            )),
            Arc::new(Int32Array::from_iter_values(
                rows.iter().map(|r| r.attempts as i32),
            )),
            Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| nan(r.solve_ms)),
            )),
        ]);
        writer.write(&RecordBatch::try_new(schema.clone(), arrays)?)?;
        Ok(rows.len())
    });
    if let Err(e) = trajectories {
        // The shard is not sealed, so its points file alone is never served: it only takes
        // space, which a failure of this kind is likely short of.
        let _ = std::fs::remove_file(&points_path);
        return Err(e);
    }
    let size = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.len() as i64)
            .map_err(|e| Error::io(p, e))
    };
    Ok(Written {
        points_rows: points_rows as i64,
        points_bytes: size(&points_path)?,
        trajectories_bytes: size(&trajectories_path)?,
    })
}

/// Writes `path` through `*.tmp`, fsync and rename, so readers only ever see whole files;
/// a failed write (a full disk) removes its `*.tmp`, leaving nothing half written.
fn write_atomically(
    path: &Path,
    schema: &SchemaRef,
    layout: &Layout,
    fill: impl FnOnce(&mut ArrowWriter<&File>) -> Result<usize>,
) -> Result<usize> {
    let tmp = path.with_extension("parquet.tmp");
    let written = (|| {
        let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut writer = ArrowWriter::try_new(&file, schema.clone(), Some(layout.properties()))?;
        let rows = fill(&mut writer)?;
        writer.close()?;
        file.sync_all().map_err(|e| Error::io(&tmp, e))?;
        Ok(rows)
    })();
    let rows = match written {
        Ok(rows) => rows,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))?;
    let dir = path
        .parent()
        .expect("shard files live in a dataset directory");
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| Error::io(dir, e))?;
    Ok(rows)
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ShardView {
    pub index: i64,
    pub first_trajectory: i64,
    pub trajectories: i64,
    pub points_rows: i64,
    pub points_bytes: i64,
    pub trajectories_bytes: i64,
    pub sealed_at_ms: i64,
    pub points_url: String,
    pub trajectories_url: String,
}

/// The sealed shards of a dataset (unsealed ones are never listed or served).
pub async fn list(c: &Coordinator, dataset_id: i64) -> Result<Vec<ShardView>> {
    c.spec(dataset_id).await?;
    let rows: Vec<(i64, i64, i64, i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT idx, first_trajectory, trajectories, points_rows, points_bytes, trajectories_bytes, sealed_at \
         FROM shards WHERE dataset_id = ? AND sealed_at IS NOT NULL ORDER BY idx",
    )
    .bind(dataset_id)
    .fetch_all(&c.db.read)
    .await?;
    Ok(rows
        .into_iter()
        .map(
            |(index, first, count, points_rows, points_bytes, trajectories_bytes, sealed_at)| {
                let url =
                    |kind: &str| format!("/api/v1/datasets/{dataset_id}/shards/{index}/{kind}");
                ShardView {
                    index,
                    first_trajectory: first,
                    trajectories: count,
                    points_rows,
                    points_bytes,
                    trajectories_bytes,
                    sealed_at_ms: sealed_at,
                    points_url: url("points"),
                    trajectories_url: url("trajectories"),
                }
            },
        )
        .collect())
}

/// The path of a sealed shard file, for download.
pub async fn sealed_file(
    c: &Coordinator,
    dataset_id: i64,
    index: i64,
    kind: &str,
) -> Result<PathBuf> {
    if !matches!(kind, "points" | "trajectories") {
        return Err(Error::NotFound(format!(
            "shard file kind {kind:?} (points or trajectories)"
        )));
    }
    let sealed: Option<Option<i64>> =
        sqlx::query_scalar("SELECT sealed_at FROM shards WHERE dataset_id = ? AND idx = ?")
            .bind(dataset_id)
            .bind(index)
            .fetch_optional(&c.db.read)
            .await?;
    match sealed {
        Some(Some(_)) => Ok(paths::shard(&c.config.data_dir, dataset_id, index, kind)),
        _ => Err(Error::NotFound(format!(
            "sealed shard {index} of dataset {dataset_id}"
        ))),
    }
}

/// A new dataset's shards, each `[index, first trajectory, trajectories]`, all waiting.
pub async fn create(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset_id: i64,
    shards: &[[u64; 3]],
) -> Result<()> {
    for chunk in shards.chunks(crate::store::INSERT_CHUNK) {
        let sql = format!(
            "INSERT INTO shards (dataset_id, idx, first_trajectory, trajectories, remaining) VALUES {}",
            crate::store::value_rows(chunk.len(), 5)
        );
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for [index, first, count] in chunk {
            q = q
                .bind(dataset_id)
                .bind(*index as i64)
                .bind(*first as i64)
                .bind(*count as i64)
                .bind(*count as i64);
        }
        q.execute(&mut **tx).await?;
    }
    Ok(())
}

/// Reopens a shard for `count` re-queued trajectories: a sealed one gets its staging file
/// back (`restore_staging`) and its Parquet files withdrawn. True if it was sealed.
pub async fn reopen(
    c: &Coordinator,
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset_id: i64,
    index: i64,
    count: i64,
) -> Result<bool> {
    let sealed: Option<i64> =
        sqlx::query_scalar("SELECT sealed_at FROM shards WHERE dataset_id = ? AND idx = ?")
            .bind(dataset_id)
            .bind(index)
            .fetch_one(&mut **tx)
            .await?;
    if sealed.is_some() {
        restore_staging(c, tx, dataset_id, index).await?;
    }
    sqlx::query(
        "UPDATE shards SET remaining = remaining + ?, sealed_at = NULL, points_rows = NULL, \
         points_bytes = NULL, trajectories_bytes = NULL WHERE dataset_id = ? AND idx = ?",
    )
    .bind(count)
    .bind(dataset_id)
    .bind(index)
    .execute(&mut **tx)
    .await?;
    Ok(sealed.is_some())
}

/// Rebuilds a sealed shard's staging file from its points Parquet file and points the
/// shard's converged results at it, so that the shard can take more results and seal again
/// (a rerun of its failed jobs). Runs inside the caller's write transaction: no job of the
/// shard can be leased or recorded meanwhile, and a failure changes nothing stored (the
/// rebuilt file of a shard still sealed is never read).
pub async fn restore_staging(
    c: &Coordinator,
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset_id: i64,
    index: i64,
) -> Result<()> {
    let (first, count): (i64, i64) = sqlx::query_as(
        "SELECT first_trajectory, trajectories FROM shards WHERE dataset_id = ? AND idx = ?",
    )
    .bind(dataset_id)
    .bind(index)
    .fetch_one(&mut **tx)
    .await?;
    let converged: Vec<i64> = sqlx::query_scalar(
        "SELECT trajectory_id FROM results WHERE dataset_id = ? AND trajectory_id >= ? \
         AND trajectory_id < ? AND status = 'converged' ORDER BY trajectory_id",
    )
    .bind(dataset_id)
    .bind(first)
    .bind(first + count)
    .fetch_all(&mut **tx)
    .await?;
    let spec = c.spec(dataset_id).await?;
    let layout = Layout::new(spec.problem()?, &spec.objective, spec.nodes as usize);
    let data_dir = c.config.data_dir.clone();
    let offsets =
        tokio::task::spawn_blocking(move || rebuild_staging(&data_dir, dataset_id, index, &layout))
            .await
            .map_err(|e| Error::Internal(format!("staging rebuild task: {e}")))??;
    let restored: Vec<i64> = offsets.iter().map(|(id, _)| *id).collect();
    if restored != converged {
        return Err(Error::Internal(format!(
            "shard {index} of dataset {dataset_id}: its points file holds {} trajectories, the \
             database {} converged ones",
            restored.len(),
            converged.len()
        )));
    }
    for (trajectory_id, offset) in offsets {
        sqlx::query(
            "UPDATE results SET staging_offset = ? WHERE dataset_id = ? AND trajectory_id = ?",
        )
        .bind(offset)
        .bind(dataset_id)
        .bind(trajectory_id)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

/// Writes the staging file of a sealed shard back from its points file (through `*.tmp`,
/// fsync and rename); returns each trajectory's record offset, by trajectory id.
fn rebuild_staging(
    data_dir: &Path,
    dataset_id: i64,
    index: i64,
    layout: &Layout,
) -> Result<Vec<(i64, i64)>> {
    let points = layout.points;
    use arrow_array::cast::AsArray;
    use arrow_array::types::{Float64Type, Int64Type};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let points_path = paths::shard(data_dir, dataset_id, index, "points");
    let file = File::open(&points_path).map_err(|e| Error::io(&points_path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)?.build()?;
    let staging = paths::staging(data_dir, dataset_id, index);
    let tmp = staging.with_extension("staging.tmp");
    let out = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let mut writer = std::io::BufWriter::new(&out);
    let record_bytes = (layout.point_values() * 8) as i64;
    let mut offsets: Vec<(i64, i64)> = Vec::new();
    let mut seen = 0usize;
    let mut written = 0i64;
    let bad = |what: String| Error::Internal(format!("{}: {what}", points_path.display()));
    for batch in reader {
        let batch = batch.map_err(|e| bad(e.to_string()))?;
        let ids = batch.column(0).as_primitive::<Int64Type>();
        // t, the states, the controls: the staging record's order (the goal columns follow).
        let values: Vec<_> = (2..2 + layout.point_values())
            .map(|k| batch.column(k).as_primitive::<Float64Type>())
            .collect();
        for row in 0..batch.num_rows() {
            let id = ids.value(row);
            if offsets.last().map(|(last, _)| *last) != Some(id) {
                if !offsets.is_empty() && seen != points {
                    return Err(bad(format!("a trajectory has {seen} of {points} points")));
                }
                offsets.push((id, written));
                seen = 0;
            }
            for column in &values {
                writer
                    .write_all(&column.value(row).to_le_bytes())
                    .map_err(|e| Error::io(&tmp, e))?;
            }
            written += record_bytes;
            seen += 1;
        }
    }
    if !offsets.is_empty() && seen != points {
        return Err(bad(format!("a trajectory has {seen} of {points} points")));
    }
    writer.flush().map_err(|e| Error::io(&tmp, e))?;
    drop(writer);
    out.sync_all().map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, &staging).map_err(|e| Error::io(&staging, e))?;
    let dir = paths::dataset_dir(data_dir, dataset_id);
    File::open(&dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| Error::io(&dir, e))?;
    Ok(offsets)
}

/// Count `n` trajectories of a shard as finished; true when that was the shard's last.
pub async fn count_down(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset_id: i64,
    shard: i64,
    n: i64,
) -> Result<bool> {
    let remaining: i64 = sqlx::query_scalar(
        "UPDATE shards SET remaining = remaining - ? WHERE dataset_id = ? AND idx = ? RETURNING remaining",
    )
    .bind(n)
    .bind(dataset_id)
    .bind(shard)
    .fetch_one(&mut **tx)
    .await?;
    Ok(remaining == 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_rolled_back_leaves_the_staging_file_as_it_was_and_offsets_follow_on() {
        let dir = tempfile::tempdir().unwrap();
        let path = paths::staging(dir.path(), 1, 0);
        let mut staging = StagingFiles::default();
        assert_eq!(staging.append(dir.path(), 1, 0, &[1; 16]).unwrap(), 0);
        staging.sync().unwrap();
        staging.settle();
        // A batch that is not recorded: its bytes are cut off again.
        assert_eq!(staging.append(dir.path(), 1, 0, &[2; 16]).unwrap(), 16);
        assert_eq!(staging.append(dir.path(), 1, 0, &[3; 16]).unwrap(), 32);
        staging.rollback();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 16);
        // The next batch goes where the rolled back one began.
        assert_eq!(staging.append(dir.path(), 1, 0, &[4; 16]).unwrap(), 16);
        staging.sync().unwrap();
        staging.settle();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes, [[1u8; 16], [4; 16]].concat());
    }
}
