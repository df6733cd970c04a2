//! Trajectory optimiser for the paper's 2-D quadcopter, and the solver fleet's worker.
//!
//! [`dynamics`] → [`transcription`] (Hermite–Simpson NLP) → [`sqp`] (our SQP, its QPs by a stage-structured interior point or clarabel)
//! → [`ocp`] (the QOC and TOC problems, continuation and retry ladder); [`validation`] re-checks
//! a claimed solution against its problem with the same transcription (the coordinator's guard).

pub mod cli;
pub mod dynamics;
pub mod error;
pub mod fleet;
pub mod ocp;
pub mod policy;
pub mod problem;
pub mod sqp;
pub mod state_space;
pub mod transcription;
pub mod validation;

pub use error::WorkerError;
