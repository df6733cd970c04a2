//! The whole pipeline on one machine, composed from the three services as Ballista's
//! standalone mode composes its scheduler and executor: the coordinator on its embedded
//! SQLite, a solver worker on every core and a trainer, all in one process and talking over
//! loopback gRPC exactly as they do across machines.
//!
//! - [`local`]: the in-process fleet, its one signal listener and its shutdown order, and
//!   `standalone` itself (a preset's datasets and sweep, tables printed at the end);
//! - [`reproduce`]: the paper's tables at its scale beside the published figures.

pub mod cli;
pub mod error;
pub mod local;
pub mod reproduce;

pub use error::{Error, Result};
