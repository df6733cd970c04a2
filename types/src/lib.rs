//! What the coordinator and the trainer share, without burn: the settings of a sweep's cells,
//! the reports that travel back, the model files and the f64 law they load into, and the
//! paper's evaluation that flies it (section "Policy evaluation").
//!
//! The trainer builds burn networks from these types and writes them in this format; the
//! coordinator validates specs, stores reports and flies models through them, linking
//! neither burn nor its kernels.

pub mod cell;
pub mod dataset;
pub mod error;
pub mod evaluation;
pub mod features;
pub mod lr_finder;
pub mod metrics;
pub mod mlp;
pub mod model;
pub mod preprocessing;
pub mod training;

pub use error::{Error, Result};
