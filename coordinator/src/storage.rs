//! The data directory's free space, watched so that a filling disk stops the intake of
//! results before it breaks anything.
//!
//! Below the reserve (`--reserve-mb`), or once a write found the disk full (ENOSPC,
//! SQLite's `SQLITE_FULL`), the coordinator is *short*: it refuses results with
//! `RESOURCE_EXHAUSTED` naming the directory and its free space (workers keep them and
//! retry), leases no new jobs (heartbeats still count), and stops the lease clock, so that
//! no job uses up an attempt waiting for the disk. The reserve is the room that sealing the
//! shards already complete and committing the queue's own bookkeeping still need. Once the
//! free space is back above the reserve, everything resumes by itself.

use crate::error::mib;
use crate::store::now_ms;
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The free space that the last look found, and the outage it belongs to.
#[derive(Debug, Default)]
struct State {
    free_bytes: u64,
    total_bytes: u64,
    /// Since when (ms) the directory has been short; `None` while it is not.
    short_since_ms: Option<i64>,
    /// A write that failed for want of space, and the free space then: it holds until
    /// space was freed and is above the reserve.
    full_error: Option<(String, u64)>,
    /// Results refused for want of space since the coordinator started.
    refused: u64,
    /// Time spent short whose leases have not yet been given back (see [`Storage::take_pause`]).
    unpaid_pause_ms: i64,
}

#[derive(Debug)]
pub struct Storage {
    data_dir: PathBuf,
    reserve_bytes: u64,
    state: Mutex<State>,
}

/// The data directory's space as the APIs show it (`/metrics`, the dataset views, the
/// dashboard's event stream).
#[derive(Debug, Clone, Serialize, PartialEq, utoipa::ToSchema)]
pub struct StorageView {
    pub data_dir: String,
    /// Bytes free for the coordinator, at the last look (at most every half second).
    pub free_bytes: u64,
    pub total_bytes: u64,
    /// Below this many free bytes results are refused.
    pub reserve_bytes: u64,
    /// Whether results are being refused for want of space.
    pub short: bool,
    pub short_since_ms: Option<i64>,
    /// Results refused for want of space since the coordinator started.
    pub results_refused: u64,
    /// What an operator should know, while short.
    pub message: Option<String>,
}

impl Storage {
    pub fn new(data_dir: &Path, reserve_bytes: u64) -> Self {
        let storage = Self {
            data_dir: data_dir.to_owned(),
            reserve_bytes,
            state: Mutex::default(),
        };
        storage.refresh();
        storage
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().expect("storage state lock")
    }

    /// Looks at the free space again; returns whether the directory is short.
    pub fn refresh(&self) -> bool {
        let mut state = self.lock();
        self.measure(&mut state);
        self.settle(&mut state)
    }

    fn measure(&self, state: &mut State) {
        match rustix::fs::statvfs(&self.data_dir) {
            Ok(s) => {
                let free = s.f_bavail.saturating_mul(s.f_frsize);
                state.free_bytes = free;
                state.total_bytes = s.f_blocks.saturating_mul(s.f_frsize);
                if free >= self.reserve_bytes
                    && state
                        .full_error
                        .as_ref()
                        .is_none_or(|(_, then)| free > *then)
                {
                    state.full_error = None;
                }
            }
            // A directory that cannot even be looked at cannot take results either.
            Err(e) => state.full_error = Some((format!("statvfs: {e}"), 0)),
        }
    }

    /// Starts or ends an outage by what the last look found; returns whether it is short.
    fn settle(&self, state: &mut State) -> bool {
        let short = state.free_bytes < self.reserve_bytes || state.full_error.is_some();
        match (short, state.short_since_ms) {
            (true, None) => {
                state.short_since_ms = Some(now_ms());
                tracing::error!(
                    data_dir = %self.data_dir.display(),
                    free_bytes = state.free_bytes,
                    reserve_bytes = self.reserve_bytes,
                    "the data directory is short of space: results are refused until it is freed"
                );
            }
            (false, Some(since)) => {
                state.short_since_ms = None;
                state.unpaid_pause_ms += now_ms() - since;
                tracing::info!(
                    data_dir = %self.data_dir.display(),
                    free_bytes = state.free_bytes,
                    short_for_ms = now_ms() - since,
                    "the data directory has room again: results are taken"
                );
            }
            _ => {}
        }
        short
    }

    /// Whether the directory was short at the last look.
    pub fn is_short(&self) -> bool {
        self.lock().short_since_ms.is_some()
    }

    /// Refuses when the directory is short, with the error workers are sent.
    pub fn check(&self) -> Result<()> {
        if self.refresh() {
            return Err(self.refusal());
        }
        Ok(())
    }

    /// Marks the directory short after a write failed for want of space.
    pub fn note_full(&self, cause: &Error) {
        let mut state = self.lock();
        self.measure(&mut state);
        state.full_error = Some((cause.to_string(), state.free_bytes));
        self.settle(&mut state);
    }

    /// Counts `n` results refused for want of space.
    pub fn count_refused(&self, n: usize) {
        self.lock().refused += n as u64;
    }

    /// The refusal of a result while short: names the directory, its free space and the
    /// reserve, and tells the worker what to do.
    pub fn refusal(&self) -> Error {
        let state = self.lock();
        Error::StorageFull {
            data_dir: self.data_dir.display().to_string(),
            free_bytes: state.free_bytes,
            reserve_bytes: self.reserve_bytes,
            cause: state.full_error.as_ref().map(|(cause, _)| cause.clone()),
        }
    }

    /// Time spent short since the last call, in ms, for the lease clock to skip; hand it
    /// back with [`Storage::untake_pause`] if it could not be applied.
    pub fn take_pause(&self) -> i64 {
        std::mem::take(&mut self.lock().unpaid_pause_ms)
    }

    pub fn untake_pause(&self, ms: i64) {
        self.lock().unpaid_pause_ms += ms;
    }

    pub fn view(&self) -> StorageView {
        let state = self.lock();
        let short = state.short_since_ms.is_some();
        StorageView {
            data_dir: self.data_dir.display().to_string(),
            free_bytes: state.free_bytes,
            total_bytes: state.total_bytes,
            reserve_bytes: self.reserve_bytes,
            short,
            short_since_ms: state.short_since_ms,
            results_refused: state.refused,
            message: short
                .then(|| short_message(&self.data_dir, state.free_bytes, self.reserve_bytes)),
        }
    }
}

fn short_message(data_dir: &Path, free: u64, reserve: u64) -> String {
    format!(
        "the data directory {} has {} free, below the reserve of {}: results are refused \
         (workers keep them and retry) and no jobs are leased until space is freed",
        data_dir.display(),
        mib(free),
        mib(reserve)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reserve_above_the_free_space_refuses_naming_the_directory_and_its_space() {
        let dir = tempfile::tempdir().unwrap();
        let roomy = Storage::new(dir.path(), 0);
        assert!(roomy.check().is_ok());
        assert!(!roomy.view().short);

        let tight = Storage::new(dir.path(), u64::MAX);
        let refusal = tight.check().unwrap_err().to_string();
        assert!(
            refusal.contains(&dir.path().display().to_string()),
            "{refusal}"
        );
        assert!(refusal.contains("free"), "{refusal}");
        let view = tight.view();
        assert!(view.short && view.short_since_ms.is_some());
        assert!(view.message.unwrap().contains("refused"));
        assert!(matches!(
            tonic::Status::from(tight.refusal()).code(),
            tonic::Code::ResourceExhausted
        ));
    }

    #[test]
    fn a_write_that_found_the_disk_full_keeps_it_short_until_space_is_freed() {
        let dir = tempfile::tempdir().unwrap();
        let storage = Storage::new(dir.path(), 0);
        let enospc = Error::io(dir.path(), std::io::Error::from_raw_os_error(28));
        assert!(enospc.is_storage_full());
        storage.note_full(&enospc);
        // Only space freed since the failure ends it (the system test `faults` frees some).
        assert!(storage.is_short());
        let refusal = storage.refusal().to_string();
        assert!(refusal.contains("No space left"), "{refusal}");
        assert_eq!(
            storage.take_pause(),
            0,
            "nothing is owed while the outage lasts"
        );
    }
}
