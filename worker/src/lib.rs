//! Trajectory optimiser for the paper's 2-D quadcopter, and the solver fleet's worker.
//!
//! [`dynamics`] → [`transcription`] (Hermite–Simpson NLP) → [`sqp`] (our SQP, its QPs by a stage-structured interior point or clarabel)
//! → [`ocp`] (the QOC and TOC problems, continuation and retry ladder).

pub mod cli;
pub mod dynamics;
pub mod error;
pub mod fleet;
pub mod ocp;
pub mod sqp;
pub mod state_space;
pub mod transcription;

pub use error::WorkerError;
