//! The `coordinator` command line.

use crate::config::ServeArgs;
use crate::{Error, Result, bench};
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use std::ffi::OsString;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "coordinator",
    version,
    about = "Coordinator of the trajectory-generation and training fleet"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the REST API, the dashboard and the fleet's gRPC services.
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

impl Cli {
    /// Parses the command line, with a `--config` TOML file (or `COORDINATOR_CONFIG`) under
    /// the flags ([`parse_with_config`]). Bad flags exit with clap's usage message.
    pub fn parse_with_config() -> Result<Self> {
        parse_with_config(&[Some("serve")])
    }
}

/// Parses the command line of `C`, with a `--config` TOML file (or `COORDINATOR_CONFIG`) as
/// the lowest-precedence source: its values become the defaults of the flags of the given
/// scopes (`None` for the top level, `Some(name)` for a subcommand), so environment
/// variables and flags still win. A key that is no flag of any scope is refused by name.
pub fn parse_with_config<C: CommandFactory + FromArgMatches>(scopes: &[Option<&str>]) -> Result<C> {
    let args: Vec<OsString> = std::env::args_os().collect();
    let mut command = C::command();
    if let Some(path) = config_path(&args) {
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let table: toml::Table = text
            .parse()
            .map_err(|e| Error::invalid("config", format!("{}: {e}", path.display())))?;
        for (key, value) in &table {
            let value = match value {
                toml::Value::String(s) => s.clone(),
                toml::Value::Integer(_) | toml::Value::Float(_) | toml::Value::Boolean(_) => {
                    value.to_string()
                }
                _ => {
                    return Err(Error::invalid(
                        format!("config.{key}"),
                        "expected a string, number or boolean",
                    ));
                }
            };
            let mut known = false;
            for scope in scopes {
                let has = |c: &clap::Command| c.get_arguments().any(|a| a.get_id() == key.as_str());
                let default: &'static str = value.clone().leak();
                let set = |a: clap::Arg| a.default_value(default);
                match scope {
                    None if has(&command) => {
                        command = command.mut_arg(key.as_str(), set);
                        known = true;
                    }
                    Some(sub) if command.find_subcommand(sub).is_some_and(has) => {
                        command = command.mut_subcommand(sub, |s| s.mut_arg(key.as_str(), set));
                        known = true;
                    }
                    _ => {}
                }
            }
            if !known || key == "config" {
                return Err(Error::invalid(
                    format!("config.{key}"),
                    format!(
                        "not a setting of {} ({})",
                        command.get_name(),
                        path.display()
                    ),
                ));
            }
        }
    }
    let matches = command
        .try_get_matches_from(args)
        .unwrap_or_else(|e| e.exit());
    C::from_arg_matches(&matches).map_err(|e| e.exit())
}

/// Resolves on ctrl-c or SIGTERM.
pub async fn shutdown_signal() {
    fleet_proto::shutdown_signal().await;
    tracing::info!("shutting down");
}

/// `--config FILE`, `--config=FILE` or `COORDINATOR_CONFIG`.
fn config_path(args: &[OsString]) -> Option<PathBuf> {
    let mut args = args.iter().map(|a| a.to_string_lossy());
    while let Some(arg) = args.next() {
        if arg == "--config" {
            return args.next().map(|p| PathBuf::from(p.as_ref()));
        }
        if let Some(path) = arg.strip_prefix("--config=") {
            return Some(PathBuf::from(path));
        }
    }
    std::env::var_os("COORDINATOR_CONFIG").map(PathBuf::from)
}
