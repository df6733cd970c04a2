//! Input→control pairs from a directory of sealed shards (schema in docs/CONTRACTS.md), split
//! by trajectory into train / validation / test. The columns are the problem's
//! ([`Columns`]): its states, then `goal_<state>` where its goals are sampled, as inputs, and
//! its controls as targets. Every file's `problem` and `objective` metadata must be the job's
//! ([`Expected`]); a file without `problem` (stored before problems were data) is the
//! quadcopter's, its objective the job's.
//!
//! The pairs live in one flat `f32` buffer sized exactly from the Parquet footers, filled batch
//! by batch as the files stream in: the paper's 11.8M pairs take about 330 MB and are never
//! copied. Subsets are lists of trajectories (contiguous row ranges), so a trajectory can only
//! ever belong to one of them.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::{DataType, Schema};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainerError};
pub use fleet_types::dataset::{
    Columns, ControlSpread, DatasetSummary, SplitSpec, Subset, SubsetSummary, TargetRange,
};
use fleet_types::evaluation::EvaluationInput;
use fleet_types::evaluation::optimality::TestTrajectory;

const POINTS_SUFFIX: &str = ".points.parquet";
const TRAJECTORIES_SUFFIX: &str = ".trajectories.parquet";
const CONVERGED: &str = "converged";
const BATCH_ROWS: usize = 8192;

/// The shards' key-value metadata (docs/CONTRACTS.md).
const PROBLEM_KEY: &str = "problem";
const OBJECTIVE_KEY: &str = "objective";
const NODES_KEY: &str = "nodes";

/// The points table's columns: `trajectory_id`, `point`, `t`, the states, the controls, and
/// the goal where goals are sampled.
fn points_schema(columns: &Columns) -> Vec<(String, DataType)> {
    let mut schema = vec![
        ("trajectory_id".to_owned(), DataType::Int64),
        ("point".to_owned(), DataType::Int32),
        ("t".to_owned(), DataType::Float64),
    ];
    let floats = columns
        .states
        .iter()
        .chain(&columns.controls)
        .cloned()
        .chain(columns.goal_columns());
    schema.extend(floats.map(|name| (name, DataType::Float64)));
    schema
}

/// The trajectories table's columns: `trajectory_id`, `x0_<state>`, `goal_<state>` where goals
/// are sampled, then the solve's outcome.
fn trajectories_schema(columns: &Columns) -> Vec<(String, DataType)> {
    let mut schema = vec![("trajectory_id".to_owned(), DataType::Int64)];
    let starts = columns
        .x0_columns()
        .into_iter()
        .chain(columns.goal_columns());
    schema.extend(starts.map(|name| (name, DataType::Float64)));
    schema.extend(
        [
            ("status", DataType::Utf8),
            ("cost", DataType::Float64),
            ("final_time", DataType::Float64),
            ("iterations", DataType::Int32),
            ("attempts", DataType::Int32),
            ("solve_ms", DataType::Float64),
        ]
        .map(|(name, t)| (name.to_owned(), t)),
    );
    schema
}

/// What a training job says its shards are: the problem and, where the job names one, the
/// objective.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    /// The problem's registry name.
    pub problem: String,
    /// `None`: whatever objective the shards name.
    pub objective: Option<String>,
}

impl Expected {
    pub fn new(problem: &str, objective: Option<&str>) -> Self {
        Self {
            problem: problem.to_owned(),
            objective: objective.map(str::to_owned),
        }
    }
}

/// One file's `problem`, `objective` and `nodes` metadata.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
struct ShardMetadata {
    problem: Option<String>,
    objective: Option<String>,
    nodes: Option<usize>,
}

impl ShardMetadata {
    fn of(path: &Path, builder: &ParquetRecordBatchReaderBuilder<File>) -> Result<Self> {
        let mut meta = Self::default();
        let pairs = builder.metadata().file_metadata().key_value_metadata();
        for kv in pairs.into_iter().flatten() {
            let value = kv.value.clone();
            match kv.key.as_str() {
                PROBLEM_KEY => meta.problem = value,
                OBJECTIVE_KEY => meta.objective = value,
                NODES_KEY => {
                    let text = value.unwrap_or_default();
                    meta.nodes = Some(text.parse().map_err(|_| TrainerError::Shard {
                        path: path.to_owned(),
                        reason: format!("metadata `{NODES_KEY}` {text:?} is not a node count"),
                    })?);
                }
                _ => {}
            }
        }
        Ok(meta)
    }
}

/// What the shards agree on: the objective and nodes, where any file names them.
#[derive(Debug, Default)]
struct Agreement {
    objective: Option<(String, PathBuf)>,
    nodes: Option<(usize, PathBuf)>,
}

impl Agreement {
    /// Checks `path`'s metadata against the job and the files read before it.
    fn check(&mut self, path: &Path, meta: ShardMetadata, expected: &Expected) -> Result<()> {
        let refuse = |reason: String| TrainerError::Shard {
            path: path.to_owned(),
            reason,
        };
        // Files without `problem` metadata predate it and are the quadcopter's.
        let problem = meta
            .problem
            .unwrap_or_else(|| worker::problem::DEFAULT.to_owned());
        if problem != expected.problem {
            return Err(refuse(format!(
                "metadata `{PROBLEM_KEY}` is {problem:?}, the job's problem is {:?}",
                expected.problem
            )));
        }
        if let Some(objective) = meta.objective {
            if let Some(wanted) = &expected.objective
                && objective != *wanted
            {
                return Err(refuse(format!(
                    "metadata `{OBJECTIVE_KEY}` is {objective:?}, the job's objective is {wanted:?}"
                )));
            }
            agree(&mut self.objective, objective, path, OBJECTIVE_KEY)?;
        }
        if let Some(nodes) = meta.nodes {
            agree(&mut self.nodes, nodes, path, NODES_KEY)?;
        }
        Ok(())
    }
}

/// Records `value` as the shards' `key`, or refuses one that differs from an earlier file's.
fn agree<T: PartialEq + std::fmt::Debug>(
    seen: &mut Option<(T, PathBuf)>,
    value: T,
    path: &Path,
    key: &str,
) -> Result<()> {
    match seen {
        Some((first, first_path)) if *first != value => Err(TrainerError::Shard {
            path: path.to_owned(),
            reason: format!(
                "metadata `{key}` is {value:?}, but {} has {first:?}",
                first_path.display()
            ),
        }),
        Some(_) => Ok(()),
        None => {
            *seen = Some((value, path.to_owned()));
            Ok(())
        }
    }
}

/// The rows of one trajectory in the pair buffers.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrajectoryRows {
    pub id: i64,
    pub start: usize,
    pub len: usize,
    pub subset: Subset,
}

/// What the trajectories table says of one converged trajectory, kept for evaluation
/// (Algorithm 1 flies from `x0` to `goal` for `final_time` and compares with `cost`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryInfo {
    pub x0: Vec<f64>,
    /// The trajectory's goal where goals are sampled; empty for a fixed target.
    pub goal: Vec<f64>,
    /// J of the dataset's objective.
    pub cost: f64,
    /// T, s.
    pub final_time: f64,
}

/// All pairs of the converged trajectories: with `n` inputs and `m` outputs
/// ([`Columns::shape`]), row `r` is `inputs[n r..n (r + 1)]` → `targets[m r..m (r + 1)]`.
pub struct Dataset {
    inputs: Vec<f32>,
    targets: Vec<f32>,
    trajectories: Vec<TrajectoryRows>,
    info: HashMap<i64, TrajectoryInfo>,
    summary: DatasetSummary,
    columns: Columns,
    objective: Option<String>,
    nodes: Option<usize>,
}

impl Dataset {
    /// Reads every sealed shard pair in `dir` (unsealed `*.tmp` files are ignored), each of
    /// `expected`'s problem and objective.
    pub fn from_shards(dir: &Path, split: &SplitSpec, expected: &Expected) -> Result<Self> {
        Self::from_lineage(&[dir.to_owned()], split, expected)
    }

    /// [`Dataset::from_shards`] over the datasets of an on-policy aggregation, the first the
    /// sweep's own and the others the rounds' additions. The first is split as ever; the
    /// others' trajectories only train and validate (`validation_fraction` of them), so the
    /// test set, and with it the evaluation, is the same in every round. Trajectory `id` of
    /// dataset `k` is `k · 2⁴⁰ + id` (the first's ids are unchanged).
    pub fn from_lineage(dirs: &[PathBuf], split: &SplitSpec, expected: &Expected) -> Result<Self> {
        split.validate()?;
        let columns = Columns::for_problem(&expected.problem)?;
        let shape = columns.shape();
        let mut shards = Vec::new();
        for (k, dir) in dirs.iter().enumerate() {
            let listed = list_shards(dir, (k as i64) << LINEAGE_ID_BITS)?;
            if listed.is_empty() {
                return Err(TrainerError::Dataset(format!(
                    "{}: no sealed shards (*{POINTS_SUFFIX} with *{TRAJECTORIES_SUFFIX})",
                    dir.display()
                )));
            }
            shards.extend(listed);
        }

        let mut statuses: HashMap<i64, (String, usize)> = HashMap::new();
        let mut info = HashMap::new();
        let mut agreement = Agreement::default();
        for (index, shard) in shards.iter().enumerate() {
            let table = read_trajectory_table(&shard.trajectories, &columns, |meta| {
                agreement.check(&shard.trajectories, meta, expected)
            })?;
            for (id, status, row) in table {
                let id = id + shard.offset;
                if status == CONVERGED {
                    info.insert(id, row);
                }
                if let Some((_, first)) = statuses.insert(id, (status, index)) {
                    return Err(TrainerError::Shard {
                        path: shard.trajectories.clone(),
                        reason: format!(
                            "trajectory {id} is also listed in {}",
                            shards[first].trajectories.display()
                        ),
                    });
                }
            }
        }
        let mut excluded = BTreeMap::new();
        let mut converged = Vec::new();
        for (id, (status, _)) in &statuses {
            if status == CONVERGED {
                converged.push(*id);
            } else {
                *excluded.entry(status.clone()).or_insert(0) += 1;
            }
        }
        let (own, added): (Vec<i64>, Vec<i64>) = converged
            .into_iter()
            .partition(|id| *id >> LINEAGE_ID_BITS == 0);
        let mut subsets = assign(split, own)?;
        subsets.extend(assign_added(split, added));

        // Footers first, one file open at a time, so the buffers are allocated once and exactly.
        let mut rows = 0usize;
        let schema = points_schema(&columns);
        for shard in &shards {
            let builder = open(&shard.points)?;
            agreement.check(
                &shard.points,
                ShardMetadata::of(&shard.points, &builder)?,
                expected,
            )?;
            verify_schema(&shard.points, builder.schema(), &schema)?;
            rows +=
                usize::try_from(builder.metadata().file_metadata().num_rows()).map_err(|_| {
                    TrainerError::Shard {
                        path: shard.points.clone(),
                        reason: "negative row count in footer".into(),
                    }
                })?;
        }
        if rows > u32::MAX as usize {
            return Err(TrainerError::Dataset(format!(
                "{rows} pairs exceed the {} a training index can address",
                u32::MAX
            )));
        }

        let mut sink = PairSink {
            inputs: Vec::with_capacity(rows * shape.inputs),
            targets: Vec::with_capacity(rows * shape.outputs),
            columns: &columns,
            trajectories: Vec::with_capacity(subsets.len()),
            subsets: &subsets,
            statuses: &statuses,
            finished: HashSet::with_capacity(subsets.len()),
            next_point: 0,
        };
        for shard in &shards {
            sink.read(&shard.points, shard.offset, open(&shard.points)?)?;
        }
        let PairSink {
            inputs,
            targets,
            trajectories,
            mut finished,
            ..
        } = sink;
        finished.extend(trajectories.last().map(|t| t.id));
        if let Some(missing) = subsets.keys().find(|id| !finished.contains(id)) {
            return Err(TrainerError::Dataset(format!(
                "trajectory {missing} is converged but has no points in any shard"
            )));
        }

        let mut summary = DatasetSummary {
            shards: shards.len(),
            trajectories: statuses.len(),
            converged: subsets.len(),
            excluded,
            train: SubsetSummary::default(),
            validation: SubsetSummary::default(),
            test: SubsetSummary::default(),
            final_control: ControlSpread::of(
                trajectories
                    .iter()
                    .filter(|t| t.subset == Subset::Train && t.len > 0)
                    .map(|t| {
                        let last = (t.start + t.len - 1) * shape.outputs;
                        targets[last..last + shape.outputs]
                            .iter()
                            .map(|v| f64::from(*v))
                            .collect()
                    }),
            ),
            target_ranges: TargetRange::of(
                trajectories
                    .iter()
                    .filter(|t| t.subset == Subset::Train)
                    .flat_map(|t| (0..t.len).map(move |point| (t, point)))
                    .map(|(t, point)| {
                        let r = t.start + point;
                        (
                            t.id,
                            point,
                            &inputs[r * shape.inputs..(r + 1) * shape.inputs],
                            &targets[r * shape.outputs..(r + 1) * shape.outputs],
                        )
                    }),
            ),
        };
        for t in &trajectories {
            let s = summary.subset_mut(t.subset);
            s.trajectories += 1;
            s.pairs += t.len;
        }
        Ok(Self {
            inputs,
            targets,
            trajectories,
            info,
            summary,
            columns,
            objective: agreement
                .objective
                .map(|(o, _)| o)
                .or_else(|| expected.objective.clone()),
            nodes: agreement.nodes.map(|(n, _)| n),
        })
    }

    /// The problem's columns the pairs hold.
    pub fn columns(&self) -> &Columns {
        &self.columns
    }

    /// The objective the shards (or, for shards without metadata, the job) name.
    pub fn objective(&self) -> Option<&str> {
        self.objective.as_deref()
    }

    /// The nodes K the shards' metadata names; `None` for shards without it.
    pub fn nodes(&self) -> Option<usize> {
        self.nodes
    }

    /// x0, goal, cost and final time of a converged trajectory, from its trajectories table.
    pub fn trajectory_info(&self, id: i64) -> Option<&TrajectoryInfo> {
        self.info.get(&id)
    }

    pub fn summary(&self) -> &DatasetSummary {
        &self.summary
    }

    pub fn trajectories(&self) -> &[TrajectoryRows] {
        &self.trajectories
    }

    pub fn inputs(&self) -> &[f32] {
        &self.inputs
    }

    pub fn targets(&self) -> &[f32] {
        &self.targets
    }

    pub(crate) fn buffers_mut(&mut self) -> (&mut [f32], &mut [f32]) {
        (&mut self.inputs, &mut self.targets)
    }

    /// Row indices of a subset, ascending.
    pub fn rows(&self, subset: Subset) -> Vec<u32> {
        let mut rows = Vec::with_capacity(self.summary.subset(subset).pairs);
        for t in self.trajectories.iter().filter(|t| t.subset == subset) {
            // `from_shards` bounds the row count by u32::MAX.
            rows.extend(t.start as u32..(t.start + t.len) as u32);
        }
        rows
    }

    /// At most `max` states (the first nx inputs of a row) of a subset, evenly spaced over
    /// its rows: what on-policy aggregation measures drift from.
    pub fn state_sample(&self, subset: Subset, max: usize) -> Vec<Vec<f64>> {
        let (rows, width, nx) = (
            self.rows(subset),
            self.columns.shape().inputs,
            self.columns.nx(),
        );
        let step = rows.len().div_ceil(max.max(1)).max(1);
        rows.iter()
            .step_by(step)
            .map(|&r| {
                let start = r as usize * width;
                self.inputs[start..start + nx]
                    .iter()
                    .map(|v| f64::from(*v))
                    .collect()
            })
            .collect()
    }

    pub fn trajectory_ids(&self, subset: Subset) -> Vec<i64> {
        self.trajectories
            .iter()
            .filter(|t| t.subset == subset)
            .map(|t| t.id)
            .collect()
    }
}

impl Dataset {
    /// What the evaluation needs of this dataset: the x0, goal, cost and final time of its
    /// test trajectories, for `objective` towards the fixed `target` (empty where goals are
    /// sampled) on `nodes` nodes.
    pub fn evaluation_input(
        &self,
        objective: &str,
        target: Vec<f64>,
        nodes: usize,
    ) -> Result<EvaluationInput> {
        let trajectories = self
            .trajectory_ids(Subset::Test)
            .into_iter()
            .map(|id| {
                let info = self.trajectory_info(id).ok_or_else(|| {
                    TrainerError::Dataset(format!("test trajectory {id} has no table row"))
                })?;
                Ok(TestTrajectory {
                    id,
                    x0: info.x0.clone(),
                    goal: info.goal.clone(),
                    final_time: info.final_time,
                    cost: info.cost,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(EvaluationInput {
            problem: self.columns.problem.clone(),
            objective: objective.to_owned(),
            target,
            nodes,
            trajectories,
        })
    }
}

impl std::fmt::Debug for Dataset {
    // The buffers run to hundreds of megabytes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("summary", &self.summary)
            .finish_non_exhaustive()
    }
}

/// `split`'s subset of each id: deterministic in the seed and the set of ids, whatever order
/// the shards list them in.
fn assign(split: &SplitSpec, mut ids: Vec<i64>) -> Result<HashMap<i64, Subset>> {
    ids.sort_unstable();
    shuffle(&mut ids, &mut ChaCha8Rng::seed_from_u64(split.seed));
    let n = ids.len();
    let test = ((n as f64 * split.test_fraction).round() as usize).max(1);
    let validation =
        ((n.saturating_sub(test) as f64 * split.validation_fraction).round() as usize).max(1);
    if n < test + validation + 1 {
        return Err(TrainerError::Dataset(format!(
            "{n} converged trajectories cannot be split into train, validation and test"
        )));
    }
    Ok(ids
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let subset = if i < test {
                Subset::Test
            } else if i < test + validation {
                Subset::Validation
            } else {
                Subset::Train
            };
            (*id, subset)
        })
        .collect())
}

/// Bits of a trajectory id below the index of its dataset in a lineage
/// ([`Dataset::from_lineage`]): a dataset holds far fewer than 2⁴⁰ trajectories.
pub const LINEAGE_ID_BITS: u32 = 40;

/// The subsets of an aggregation round's trajectories: `validation_fraction` of them (by the
/// split's seed, whatever order they are listed in) validate, the rest train, none test.
fn assign_added(split: &SplitSpec, mut ids: Vec<i64>) -> HashMap<i64, Subset> {
    ids.sort_unstable();
    shuffle(&mut ids, &mut ChaCha8Rng::seed_from_u64(split.seed));
    let validation = (ids.len() as f64 * split.validation_fraction).round() as usize;
    ids.iter()
        .enumerate()
        .map(|(i, id)| {
            let subset = if i < validation {
                Subset::Validation
            } else {
                Subset::Train
            };
            (*id, subset)
        })
        .collect()
}

/// Fisher–Yates with a multiply-shift bound: the bias is below n / 2^64 and, unlike rejection
/// sampling, the stream consumed is the same on every platform.
pub(crate) fn shuffle<T>(items: &mut [T], rng: &mut impl RngCore) {
    for i in (1..items.len()).rev() {
        let j = ((rng.next_u64() as u128 * (i as u128 + 1)) >> 64) as usize;
        items.swap(i, j);
    }
}

struct ShardFiles {
    points: PathBuf,
    trajectories: PathBuf,
    /// Added to the file's trajectory ids (see [`Dataset::from_lineage`]).
    offset: i64,
}

fn list_shards(dir: &Path, offset: i64) -> Result<Vec<ShardFiles>> {
    let entries = std::fs::read_dir(dir).map_err(|e| TrainerError::io(dir, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| TrainerError::io(dir, e))?;
        if let Some(name) = entry.file_name().to_str() {
            names.push(name.to_owned());
        }
    }
    names.sort();
    let mut shards = Vec::new();
    for name in &names {
        if let Some(stem) = name.strip_suffix(POINTS_SUFFIX) {
            let trajectories = format!("{stem}{TRAJECTORIES_SUFFIX}");
            if !names.contains(&trajectories) {
                return Err(TrainerError::Shard {
                    path: dir.join(name),
                    reason: format!("its companion {trajectories} is missing"),
                });
            }
            shards.push(ShardFiles {
                points: dir.join(name),
                trajectories: dir.join(trajectories),
                offset,
            });
        } else if let Some(stem) = name.strip_suffix(TRAJECTORIES_SUFFIX)
            && !names.contains(&format!("{stem}{POINTS_SUFFIX}"))
        {
            return Err(TrainerError::Shard {
                path: dir.join(name),
                reason: format!("its companion {stem}{POINTS_SUFFIX} is missing"),
            });
        }
    }
    Ok(shards)
}

fn open(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let file = File::open(path).map_err(|e| TrainerError::io(path, e))?;
    ParquetRecordBatchReaderBuilder::try_new(file).map_err(|cause| TrainerError::Parquet {
        path: path.to_owned(),
        cause,
    })
}

fn verify_schema(path: &Path, schema: &Schema, expected: &[(String, DataType)]) -> Result<()> {
    for (name, data_type) in expected {
        let field = schema
            .field_with_name(name)
            .map_err(|_| TrainerError::Schema {
                path: path.to_owned(),
                column: name.clone(),
                reason: "missing (required by docs/CONTRACTS.md)".into(),
            })?;
        let matches = match data_type {
            DataType::Utf8 => matches!(
                field.data_type(),
                DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
            ),
            other => field.data_type() == other,
        };
        if !matches {
            return Err(TrainerError::Schema {
                path: path.to_owned(),
                column: name.clone(),
                reason: format!("has type {}, expected {data_type}", field.data_type()),
            });
        }
    }
    Ok(())
}

/// Streams the named columns of a verified file in record batches.
fn batches(
    path: &Path,
    builder: ParquetRecordBatchReaderBuilder<File>,
    columns: &[String],
) -> Result<impl Iterator<Item = Result<RecordBatch>>> {
    let mask =
        ProjectionMask::columns(builder.parquet_schema(), columns.iter().map(String::as_str));
    let reader = builder
        .with_projection(mask)
        .with_batch_size(BATCH_ROWS)
        .build()
        .map_err(|cause| TrainerError::Parquet {
            path: path.to_owned(),
            cause,
        })?;
    let path = path.to_owned();
    Ok(reader.map(move |batch| {
        batch.map_err(|cause| TrainerError::Arrow {
            path: path.clone(),
            cause,
        })
    }))
}

fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a dyn Array> {
    let array = batch
        .column_by_name(name)
        .ok_or_else(|| TrainerError::Schema {
            path: path.to_owned(),
            column: name.into(),
            reason: "missing from record batch".into(),
        })?;
    if array.null_count() > 0 {
        return Err(TrainerError::Schema {
            path: path.to_owned(),
            column: name.into(),
            reason: format!("has {} null values", array.null_count()),
        });
    }
    Ok(array.as_ref())
}

fn wrong_type(path: &Path, name: &str) -> TrainerError {
    TrainerError::Schema {
        path: path.to_owned(),
        column: name.into(),
        reason: "changed type between record batches".into(),
    }
}

fn f64_column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a [f64]> {
    Ok(column(path, batch, name)?
        .as_primitive_opt::<Float64Type>()
        .ok_or_else(|| wrong_type(path, name))?
        .values())
}

/// The float columns `names` of a batch, in order.
fn f64_columns<'a>(
    path: &Path,
    batch: &'a RecordBatch,
    names: &[String],
) -> Result<Vec<&'a [f64]>> {
    names
        .iter()
        .map(|name| f64_column(path, batch, name))
        .collect()
}

/// The trajectories table at `path` of `columns`' problem, its metadata passed to `check`
/// before anything else is read.
fn read_trajectory_table(
    path: &Path,
    columns: &Columns,
    check: impl FnOnce(ShardMetadata) -> Result<()>,
) -> Result<Vec<(i64, String, TrajectoryInfo)>> {
    let builder = open(path)?;
    check(ShardMetadata::of(path, &builder)?)?;
    verify_schema(path, builder.schema(), &trajectories_schema(columns))?;
    let mut out = Vec::new();
    let (x0_names, goal_names) = (columns.x0_columns(), columns.goal_columns());
    let mut wanted: Vec<String> = ["trajectory_id", "status", "cost", "final_time"]
        .map(str::to_owned)
        .to_vec();
    wanted.extend(x0_names.iter().chain(&goal_names).cloned());
    for batch in batches(path, builder, &wanted)? {
        let batch = batch?;
        let x0 = f64_columns(path, &batch, &x0_names)?;
        let goal = f64_columns(path, &batch, &goal_names)?;
        let cost = f64_column(path, &batch, "cost")?;
        let final_time = f64_column(path, &batch, "final_time")?;
        let ids = column(path, &batch, "trajectory_id")?
            .as_primitive_opt::<Int64Type>()
            .ok_or_else(|| wrong_type(path, "trajectory_id"))?;
        let status = column(path, &batch, "status")?;
        let strings: Box<dyn Iterator<Item = Option<&str>>> = match status.data_type() {
            DataType::Utf8 => Box::new(status.as_string::<i32>().iter()),
            DataType::LargeUtf8 => Box::new(status.as_string::<i64>().iter()),
            DataType::Utf8View => Box::new(status.as_string_view().iter()),
            _ => return Err(wrong_type(path, "status")),
        };
        for (row, (id, status)) in ids.values().iter().zip(strings).enumerate() {
            let info = TrajectoryInfo {
                x0: x0.iter().map(|c| c[row]).collect(),
                goal: goal.iter().map(|c| c[row]).collect(),
                cost: cost[row],
                final_time: final_time[row],
            };
            // `column` has rejected nulls.
            out.push((*id, status.unwrap_or_default().to_owned(), info));
        }
    }
    Ok(out)
}

/// Appends the points of one file after another, checking the contract's ordering as it goes.
struct PairSink<'a> {
    inputs: Vec<f32>,
    targets: Vec<f32>,
    columns: &'a Columns,
    trajectories: Vec<TrajectoryRows>,
    subsets: &'a HashMap<i64, Subset>,
    statuses: &'a HashMap<i64, (String, usize)>,
    finished: HashSet<i64>,
    next_point: i32,
}

impl PairSink<'_> {
    fn read(
        &mut self,
        path: &Path,
        offset: i64,
        builder: ParquetRecordBatchReaderBuilder<File>,
    ) -> Result<()> {
        let (input_names, output_names) = (self.columns.inputs(), self.columns.outputs());
        let mut wanted = vec!["trajectory_id".to_owned(), "point".to_owned()];
        wanted.extend(input_names.iter().chain(&output_names).cloned());
        let outputs = output_names.len();
        let bad = |reason: String| TrainerError::Shard {
            path: path.to_owned(),
            reason,
        };
        for batch in batches(path, builder, &wanted)? {
            let batch = batch?;
            let ids = column(path, &batch, "trajectory_id")?
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(|| wrong_type(path, "trajectory_id"))?
                .values();
            let points = column(path, &batch, "point")?
                .as_primitive_opt::<Int32Type>()
                .ok_or_else(|| wrong_type(path, "point"))?
                .values();
            let inputs = f64_columns(path, &batch, &input_names)?;
            let controls = f64_columns(path, &batch, &output_names)?;
            for row in 0..batch.num_rows() {
                let (id, point) = (ids[row] + offset, points[row]);
                let current = self.trajectories.last().map(|t| t.id);
                if current != Some(id) {
                    if let Some(done) = current {
                        self.finished.insert(done);
                    }
                    let subset = *self.subsets.get(&id).ok_or_else(|| {
                        bad(match self.statuses.get(&id) {
                            Some((status, _)) => {
                                format!("points for trajectory {id} whose status is {status}")
                            }
                            None => format!(
                                "points for trajectory {id}, absent from the trajectory tables"
                            ),
                        })
                    })?;
                    if self.finished.contains(&id) {
                        return Err(bad(format!(
                            "points of trajectory {id} are not contiguous (rows must be ordered by trajectory_id, point)"
                        )));
                    }
                    self.trajectories.push(TrajectoryRows {
                        id,
                        start: self.targets.len() / outputs,
                        len: 0,
                        subset,
                    });
                    self.next_point = 0;
                }
                if point != self.next_point {
                    return Err(bad(format!(
                        "trajectory {id}: point {point} where {} was expected",
                        self.next_point
                    )));
                }
                self.next_point += 1;
                for (name, values) in input_names.iter().zip(&inputs) {
                    self.inputs
                        .push(finite(values[row], name, id, point).map_err(&bad)?);
                }
                for (name, values) in output_names.iter().zip(&controls) {
                    self.targets
                        .push(finite(values[row], name, id, point).map_err(&bad)?);
                }
                if let Some(t) = self.trajectories.last_mut() {
                    t.len += 1;
                }
            }
        }
        Ok(())
    }
}

fn finite(value: f64, column: &str, id: i64, point: i32) -> Result<f32, String> {
    let narrowed = value as f32;
    if narrowed.is_finite() {
        Ok(narrowed)
    } else {
        Err(format!(
            "trajectory {id} point {point}: {column} = {value} is not a finite f32"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_deterministic_disjoint_and_sized() {
        let spec = SplitSpec {
            seed: 7,
            ..SplitSpec::default()
        };
        let ids: Vec<i64> = (0..1000).collect();
        let a = assign(&spec, ids.clone()).unwrap();
        let mut reversed = ids.clone();
        reversed.reverse();
        assert_eq!(a, assign(&spec, reversed).unwrap());
        let count = |s| a.values().filter(|v| **v == s).count();
        // The paper's 80 / 10 / 10.
        assert_eq!(count(Subset::Test), 100);
        assert_eq!(count(Subset::Validation), 100);
        assert_eq!(count(Subset::Train), 800);
        let other = SplitSpec { seed: 8, ..spec };
        assert_ne!(a, assign(&other, ids).unwrap());
    }

    #[test]
    fn split_refuses_too_few_trajectories_and_bad_fractions() {
        assert!(assign(&SplitSpec::default(), vec![1, 2]).is_err());
        assert!(assign(&SplitSpec::default(), vec![1, 2, 3]).is_ok());
        let bad = SplitSpec {
            test_fraction: 1.0,
            ..SplitSpec::default()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("test_fraction"), "{err}");
    }

    #[test]
    fn an_aggregation_rounds_trajectories_never_test() {
        let spec = SplitSpec::default();
        let ids: Vec<i64> = (0..90).map(|i| (1 << LINEAGE_ID_BITS) + i).collect();
        let a = assign_added(&spec, ids.clone());
        let count = |s| a.values().filter(|v| **v == s).count();
        assert_eq!(count(Subset::Test), 0);
        assert_eq!(count(Subset::Validation), 10);
        assert_eq!(count(Subset::Train), 80);
        let mut reversed = ids;
        reversed.reverse();
        assert_eq!(a, assign_added(&spec, reversed));
    }

    #[test]
    fn shuffle_is_a_permutation() {
        let mut v: Vec<u32> = (0..500).collect();
        shuffle(&mut v, &mut ChaCha8Rng::seed_from_u64(1));
        assert_ne!(v, (0..500).collect::<Vec<_>>());
        v.sort_unstable();
        assert_eq!(v, (0..500).collect::<Vec<_>>());
    }
}
