//! The `standalone` command line: the pipeline by default, `reproduce` for the paper.

use crate::Result;
use crate::local::StandaloneArgs;
use crate::reproduce::ReproduceArgs;
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "standalone",
    version,
    about = "The whole pipeline on this machine: coordinator, workers on every core and a trainer in one process",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Without a subcommand: a preset's datasets and sweep, tables printed at the end.
    #[command(flatten)]
    pub run: StandaloneArgs,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Reproduce the paper's tables at its scale on this machine (the pipeline with the
    /// paper's settings) and write a report beside the published figures.
    Reproduce(ReproduceArgs),
}

impl Cli {
    /// The command line over a `--config` TOML file, as `coordinator serve` reads one.
    pub fn parse_with_config() -> Result<Self> {
        Ok(coordinator::cli::parse_with_config(&[
            None,
            Some("reproduce"),
        ])?)
    }
}

pub async fn run(cli: Cli) -> Result<()> {
    match cli.command {
        None => crate::local::run(cli.run).await,
        Some(Command::Reproduce(args)) => crate::reproduce::run(args).await,
    }
}
