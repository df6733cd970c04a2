//! The policies fleet jobs are warm-started from (issue 28): a job names a finished cell's
//! model and the SHA-256 of its two files; the worker fetches each model once
//! (`Training.FetchModel`) into its cache directory, checks both digests, and keeps the
//! loaded policy for every later job of that model. A file already in the cache with the
//! stated digest is not fetched again (a restarted worker reuses it); one that downloads
//! with another digest is refused and removed, and the job fails with that reason.

use crate::WorkerError;
use crate::policy::{self, WarmStart};
use crate::problem::Problem;
use fleet_proto::TrainingClient;
use fleet_proto::v1::{self, ModelRequest};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;

/// A model as a job names it: the cell and the digests of its card and weights.
type ModelKey = (u64, u32, String, String);

pub struct ModelStore {
    client: TrainingClient,
    dir: PathBuf,
    loaded: HashMap<ModelKey, Arc<WarmStart>>,
}

impl ModelStore {
    /// A store that caches models under `dir` (created when the first model is fetched).
    pub fn new(client: TrainingClient, dir: PathBuf) -> Self {
        Self {
            client,
            dir,
            loaded: HashMap::new(),
        }
    }

    /// The policy `model` names, for `problem`: loaded already, read from the cache where
    /// its files have the stated digests, or fetched and checked first.
    pub async fn policy(
        &mut self,
        model: &v1::WarmStartModel,
        problem: &dyn Problem,
    ) -> Result<Arc<WarmStart>, WorkerError> {
        let key = (
            model.sweep_id,
            model.cell,
            model.card_sha256.clone(),
            model.weights_sha256.clone(),
        );
        if let Some(policy) = self.loaded.get(&key) {
            return Ok(policy.clone());
        }
        let dir = self.dir.join(format!(
            "sweep-{:05}-cell-{:05}",
            model.sweep_id, model.cell
        ));
        tokio::fs::create_dir_all(&dir)
            .await
            .map_err(|e| WorkerError::io(dir.display().to_string(), e))?;
        let files = [
            (
                policy::CARD_FILE,
                "warm_start.card_sha256",
                &model.card_sha256,
            ),
            (
                policy::SAFETENSORS_FILE,
                "warm_start.weights_sha256",
                &model.weights_sha256,
            ),
        ];
        for (name, field, digest) in files {
            if !is_sha256(digest) {
                return Err(WorkerError::invalid(
                    field,
                    format!("{digest:?} is not a lowercase hex SHA-256"),
                ));
            }
            let path = dir.join(name);
            if digest_of(&path).await.as_deref() == Some(digest.as_str()) {
                continue;
            }
            self.fetch(model, name, &path, field, digest).await?;
        }
        let policy = Arc::new(WarmStart::load(&dir, problem)?);
        tracing::info!(
            sweep_id = model.sweep_id,
            cell = model.cell,
            "warm-start model loaded"
        );
        self.loaded.insert(key, policy.clone());
        Ok(policy)
    }

    /// Downloads one file of `model` through a temporary file beside `path`, which becomes
    /// `path` only once its digest is `digest`.
    async fn fetch(
        &mut self,
        model: &v1::WarmStartModel,
        name: &str,
        path: &Path,
        field: &str,
        digest: &str,
    ) -> Result<(), WorkerError> {
        let what = format!("{name} of cell {} of sweep {}", model.cell, model.sweep_id);
        let mut stream = self
            .client
            .fetch_model(ModelRequest {
                sweep_id: model.sweep_id,
                cell: model.cell,
                name: name.to_owned(),
            })
            .await
            .map_err(|s| {
                WorkerError::invalid("warm_start", format!("fetching {what}: {}", s.message()))
            })?
            .into_inner();
        let partial = path.with_extension("partial");
        let io = |e| WorkerError::io(partial.display().to_string(), e);
        let mut file = tokio::fs::File::create(&partial).await.map_err(io)?;
        while let Some(chunk) = stream.message().await.map_err(|s| {
            WorkerError::invalid("warm_start", format!("fetching {what}: {}", s.message()))
        })? {
            file.write_all(&chunk.data).await.map_err(io)?;
        }
        file.sync_all().await.map_err(io)?;
        drop(file);
        let got = digest_of(&partial).await;
        if got.as_deref() != Some(digest) {
            let _ = tokio::fs::remove_file(&partial).await;
            return Err(WorkerError::invalid(
                field,
                format!(
                    "{what} has SHA-256 {}, not the job's {digest}; the model is refused",
                    got.as_deref().unwrap_or("(unreadable)")
                ),
            ));
        }
        tokio::fs::rename(&partial, path).await.map_err(io)
    }
}

/// The digest of the file at `path`; `None` where it cannot be read (not cached yet).
async fn digest_of(path: &Path) -> Option<String> {
    let path = path.to_owned();
    tokio::task::spawn_blocking(move || policy::file_sha256(&path).ok())
        .await
        .ok()
        .flatten()
}

fn is_sha256(digest: &str) -> bool {
    digest.len() == 64
        && digest
            .bytes()
            .all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}
