//! Writes a trained cell in the format of `fleet_types::model` (plus the burn record
//! `model.bpk`) and reads it back into burn.
//!
//! Each file is written to a scratch file and renamed, so a reader never sees half a model.

use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use serde::Serialize;

use crate::error::{Result, TrainerError};
use crate::mlp::Mlp;
use crate::policy::Policy;
use crate::training::TrainedModel;
pub use fleet_types::model::{
    CARD_FILE, ModelCard, RECORD_FILE, REPORT_FILE, SAFETENSORS_FILE, TrainingReport, load_card,
    load_layers, safetensors_bytes,
};

#[derive(Clone, Debug)]
pub struct ExportedFiles {
    pub safetensors: PathBuf,
    pub card: PathBuf,
    pub record: PathBuf,
    pub report: PathBuf,
}

pub fn save(trained: &TrainedModel, dir: &Path) -> Result<ExportedFiles> {
    std::fs::create_dir_all(dir).map_err(|e| TrainerError::io(dir, e))?;
    let files = ExportedFiles {
        safetensors: dir.join(SAFETENSORS_FILE),
        card: dir.join(CARD_FILE),
        record: dir.join(RECORD_FILE),
        report: dir.join(REPORT_FILE),
    };

    let card = ModelCard::new(
        &trained.spec,
        &trained.columns,
        trained.preprocessing.clone(),
        trained.test.clone(),
    );
    write_atomically(&files.card, &to_json(&files.card, &card)?)?;
    write_atomically(
        &files.safetensors,
        &safetensors_bytes(&trained.model.layers(), &files.safetensors)?,
    )?;

    // burnpack writes through its own scratch file and rename.
    trained
        .model
        .clone()
        .save_file(&files.record)
        .map_err(|e| TrainerError::export(&files.record, e))?;

    let report = TrainingReport {
        spec: trained.spec,
        columns: Some(trained.columns.clone()),
        settings: trained.settings.clone(),
        dataset: trained.dataset.clone(),
        preprocessing: trained.preprocessing.clone(),
        initial_learning_rate: trained.initial_learning_rate,
        lr_finder: trained.lr_finder.clone(),
        history: trained.history.clone(),
        best_epoch: trained.best_epoch,
        stop_reason: trained.stop_reason,
        tries: trained.tries.clone(),
        test: trained.test.clone(),
    };
    write_atomically(&files.report, &to_json(&files.report, &report)?)?;
    Ok(files)
}

/// Rebuilds the policy from `model.safetensors` + `model.json`, as a user without burn would.
pub fn load_safetensors(dir: &Path, device: &Device) -> Result<Policy> {
    let card = load_card(dir)?;
    let layers = load_layers(dir, &card)?;
    Ok(Policy {
        model: Mlp::from_layers(layers, card.policy.architecture.activation, device)?,
        preprocessing: card.policy.preprocessing,
    })
}

/// Rebuilds the policy from the burn record `model.bpk` + `model.json`.
pub fn load_record(dir: &Path, device: &Device) -> Result<Policy> {
    let card = load_card(dir)?;
    let path = dir.join(RECORD_FILE);
    // The skeleton's values are overwritten by the record, path by path.
    let shape = card.policy.preprocessing.shape();
    let model = Mlp::init(&card.spec(), shape, 0, device)?
        .try_load_file(&path)
        .map_err(|e| TrainerError::export(&path, e))?;
    Ok(Policy {
        model,
        preprocessing: card.policy.preprocessing,
    })
}

fn to_json(path: &Path, value: &impl Serialize) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(value).map_err(|e| TrainerError::export(path, e))
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_owned();
    name.push(".tmp");
    path.with_file_name(name)
}

fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_path(path);
    let write = || -> std::io::Result<()> {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()
    };
    write().map_err(|e| TrainerError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainerError::io(path, e))
}
