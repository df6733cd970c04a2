//! The `coordinator` command line.

use crate::config::ServeArgs;
use crate::{Result, bench};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "coordinator",
    version,
    about = "Coordinator of the trajectory generation fleet"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the REST API and the workers' gRPC service.
    Serve(ServeArgs),
    /// Measure ingestion: simulated workers submit pre-solved results as fast as they can.
    BenchIngest(bench::BenchArgs),
}

pub async fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Serve(args) => {
            let config = args.into_config()?;
            crate::serve(config, |_, _| {}, shutdown_signal()).await
        }
        Command::BenchIngest(args) => bench::run(args).await,
    }
}

/// Resolves on ctrl-c or SIGTERM.
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("installing a SIGTERM handler only fails outside a runtime");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    tracing::info!("shutting down");
}
