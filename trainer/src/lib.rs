//! Supervised imitation of optimal state feedback (Tailor & Izzo, section "Deep neural network
//! training"): burn MLPs trained on the state→control pairs of the fleet's Parquet shards.
//!
//! [`dataset::Dataset::from_shards`] → [`preprocessing::PreparedDataset::new`] →
//! [`training::train_cell`] (one grid cell; per-epoch metrics through a callback) →
//! [`export::save`].

pub mod backend;
pub mod backprop;
pub mod bench;
pub mod cli;
pub mod dataset;
pub mod error;
pub mod export;
pub mod fleet;
pub mod metrics;
pub mod mlp;
pub mod policy;
pub mod preprocessing;
pub mod training;

pub use error::{Result, TrainerError};
