//! The data directory's layout, in one place:
//!
//! ```text
//! <data_dir>/coordinator.db
//! <data_dir>/datasets/<id>/shard-<index>.{points,trajectories}.parquet   sealed shards
//! <data_dir>/datasets/<id>/shard-<index>.staging                          results being collected
//! <data_dir>/sweeps/sweep-<id>/cell-<idx>/                                a trained cell's model
//! <data_dir>/sweeps/sweep-<id>/cell-<idx>.upload-<lease>/                 an upload in progress
//! ```

use std::path::{Path, PathBuf};

pub const DATABASE_FILE: &str = "coordinator.db";

/// The model files a trained cell must upload, as `trainer::export::save` writes them.
pub const MODEL_FILES: [&str; 4] = [
    fleet_types::model::SAFETENSORS_FILE,
    fleet_types::model::CARD_FILE,
    fleet_types::model::RECORD_FILE,
    fleet_types::model::REPORT_FILE,
];

pub fn database(data_dir: &Path) -> PathBuf {
    data_dir.join(DATABASE_FILE)
}

pub fn dataset_dir(data_dir: &Path, dataset_id: i64) -> PathBuf {
    data_dir.join("datasets").join(dataset_id.to_string())
}

/// `kind` is `points` or `trajectories`.
pub fn shard(data_dir: &Path, dataset_id: i64, index: i64, kind: &str) -> PathBuf {
    dataset_dir(data_dir, dataset_id).join(format!("shard-{index:05}.{kind}.parquet"))
}

pub fn staging(data_dir: &Path, dataset_id: i64, index: i64) -> PathBuf {
    dataset_dir(data_dir, dataset_id).join(format!("shard-{index:05}.staging"))
}

pub fn sweeps_dir(data_dir: &Path) -> PathBuf {
    data_dir.join("sweeps")
}

fn sweep_dir(data_dir: &Path, sweep_id: i64) -> PathBuf {
    sweeps_dir(data_dir).join(format!("sweep-{sweep_id:05}"))
}

/// Where a trained cell's model files live.
pub fn model_dir(data_dir: &Path, sweep_id: i64, cell: i64) -> PathBuf {
    sweep_dir(data_dir, sweep_id).join(format!("cell-{cell:05}"))
}

/// Where an upload collects until its training result makes it the cell's model.
pub fn upload_dir(data_dir: &Path, sweep_id: i64, cell: i64, lease_id: i64) -> PathBuf {
    sweep_dir(data_dir, sweep_id).join(format!("cell-{cell:05}.upload-{lease_id}"))
}

/// The (sweep, cell, lease) of an upload directory `upload_dir` made, if `sweep` and
/// `entry` are the names of its two levels.
pub fn parse_upload(sweep: &str, entry: &str) -> Option<(i64, i64, i64)> {
    let sweep_id = sweep.strip_prefix("sweep-")?.parse().ok()?;
    let (cell, lease) = entry.strip_prefix("cell-")?.split_once(".upload-")?;
    Some((sweep_id, cell.parse().ok()?, lease.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_upload_directory_parses_back_to_its_lease() {
        let dir = upload_dir(Path::new("/d"), 7, 12, 3);
        let sweep = dir.parent().unwrap().file_name().unwrap().to_str().unwrap();
        let entry = dir.file_name().unwrap().to_str().unwrap();
        assert_eq!(parse_upload(sweep, entry), Some((7, 12, 3)));
        assert_eq!(parse_upload(sweep, "cell-00012"), None);
    }
}
