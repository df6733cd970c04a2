//! `coordinator standalone`: the whole pipeline on one machine with one command. The
//! coordinator on its embedded SQLite, solver workers on every core and a CPU trainer, all
//! in this process (the same fleet code that runs across machines, over loopback gRPC);
//! it submits a preset's QOC and TOC datasets and its sweep, shows progress, and prints the
//! paper's tables when the sweep is evaluated.

use crate::config::ServeArgs;
use crate::dataset::{self, DatasetSpec};
use crate::sweep::{self, SweepSpec};
use crate::tables::{self, Kind};
use crate::{Addresses, Coordinator, Error, Result, preset};
use clap::Args;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::net::{Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use trainer::backend::Backend;

#[derive(Debug, Clone, Args)]
pub struct StandaloneArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// What to run: demo (minutes on a laptop) or paper (the paper's full setup).
    #[arg(long, env = "COORDINATOR_PRESET", default_value = "demo")]
    pub preset: String,
    /// Solver threads of the in-process worker [default: one per core].
    #[arg(long, env = "COORDINATOR_WORKER_THREADS")]
    pub worker_threads: Option<usize>,
    /// Exit once the tables are printed instead of keeping the dashboard up.
    #[arg(long)]
    pub exit_when_done: bool,
}

/// How often the progress bars are refreshed.
const REFRESH: Duration = Duration::from_millis(500);

pub async fn run(args: StandaloneArgs) -> Result<()> {
    if !preset::NAMES.contains(&args.preset.as_str()) {
        return Err(Error::invalid(
            "preset",
            format!(
                "{:?} is not one of {}",
                args.preset,
                preset::NAMES.join(", ")
            ),
        ));
    }
    if args.worker_threads == Some(0) {
        return Err(Error::invalid("worker-threads", "must be at least 1"));
    }
    let config = args.serve.into_config()?;
    let data_dir = config.data_dir.clone();
    let token = config.token.clone();
    let mut served = crate::InProcess::start(config, crate::cli::shutdown_signal()).await?;
    let (c, addresses) = (served.coordinator.clone(), served.addresses);
    let (dashboard, grpc) = urls(&addresses);

    let token_file = write_token(&data_dir, token.as_deref())?;
    let threads = args
        .worker_threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    spawn_fleet(
        &grpc,
        threads,
        token_file,
        data_dir.join("trainer-cache"),
        Backend::Flex,
    );

    let (datasets, sweep_id) = submit(&c, &args.preset).await?;
    println!(
        "preset {}: datasets {} (QOC) and {} (TOC), sweep {sweep_id}; {threads} solver threads and a CPU trainer in this process",
        args.preset, datasets[0], datasets[1]
    );
    println!("dashboard: {dashboard}");
    watch(&c, &datasets, &[sweep_id]).await?;
    for kind in [Kind::Mae, Kind::Optimality, Kind::Stability] {
        let table = tables::build(&c.db, sweep_id, kind).await?;
        println!("\n{}", table.to_markdown());
    }
    println!(
        "tables as CSV or JSON: {dashboard}api/v1/sweeps/{sweep_id}/tables/{{mae,optimality,stability,profiles}}?format=csv"
    );
    if args.exit_when_done {
        served.stop();
    } else {
        println!("done; the dashboard stays up at {dashboard} (ctrl-c to stop)");
    }
    served.finished().await
}

/// The token file the in-process fleet reads, when the coordinator has a token.
pub(crate) fn write_token(
    data_dir: &std::path::Path,
    token: Option<&str>,
) -> Result<Option<PathBuf>> {
    match token {
        Some(t) => {
            let path = data_dir.join("standalone.token");
            std::fs::write(&path, t).map_err(|e| Error::io(&path, e))?;
            Ok(Some(path))
        }
        None => Ok(None),
    }
}

/// The dashboard's URL and the gRPC URL the in-process fleet dials: loopback when the
/// coordinator listens on every interface.
pub(crate) fn urls(addresses: &Addresses) -> (String, String) {
    let local = |a: SocketAddr| {
        if a.ip().is_unspecified() {
            SocketAddr::new(Ipv4Addr::LOCALHOST.into(), a.port())
        } else {
            a
        }
    };
    (
        format!("http://{}/", local(addresses.http)),
        format!("http://{}", local(addresses.grpc)),
    )
}

/// The worker and the trainer, each on threads of its own with its own runtime, exactly as
/// their binaries run them; they stop with the process.
pub(crate) fn spawn_fleet(
    grpc: &str,
    threads: usize,
    token_file: Option<PathBuf>,
    cache_dir: PathBuf,
    backend: Backend,
) {
    let worker = worker::fleet::FleetArgs {
        coordinator: grpc.to_owned(),
        threads: Some(threads),
        token_file: token_file.clone(),
        host: Some("standalone".into()),
    };
    std::thread::spawn(move || {
        if let Err(e) = worker::fleet::run(worker) {
            tracing::error!(error = %e, "in-process worker stopped");
        }
    });
    let trainer = trainer::fleet::FleetArgs {
        coordinator: grpc.to_owned(),
        backend,
        token_file,
        host: Some("standalone".into()),
        cache_dir,
    };
    std::thread::spawn(move || {
        if let Err(e) = trainer::fleet::run(trainer) {
            tracing::error!(error = %e, "in-process trainer stopped");
        }
    });
}

/// The preset's QOC and TOC datasets and its sweep over both.
async fn submit(c: &Arc<Coordinator>, name: &str) -> Result<([i64; 2], i64)> {
    let mut datasets = [0; 2];
    for (slot, objective) in datasets.iter_mut().zip(["qoc", "toc"]) {
        let body = preset::expand_dataset(
            format!(r#"{{"preset":"{name}","objective":"{objective}"}}"#).as_bytes(),
        )?;
        let spec = DatasetSpec::from_json(&body, c.config.max_trajectories)?;
        *slot = dataset::create(&c.db, &spec).await?;
    }
    let body = preset::expand_sweep(
        format!(
            r#"{{"preset":"{name}","datasets":[{},{}]}}"#,
            datasets[0], datasets[1]
        )
        .as_bytes(),
    )?;
    let sweep_id = sweep::create(&c.db, &SweepSpec::from_json(&body)?).await?;
    Ok((datasets, sweep_id))
}

fn bar(progress: &MultiProgress, len: u64, label: &str) -> ProgressBar {
    let bar = progress.add(ProgressBar::new(len));
    bar.set_style(
        ProgressStyle::with_template("{prefix:>22} [{bar:40}] {pos}/{len} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_owned());
    bar
}

/// Progress bars until every sweep is completed (or cancelled from the dashboard).
pub(crate) async fn watch(c: &Arc<Coordinator>, datasets: &[i64], sweeps: &[i64]) -> Result<()> {
    let progress = MultiProgress::new();
    let mut solve_bars = Vec::new();
    for &id in datasets {
        let view = dataset::view(&c.db, id).await?;
        let label = format!(
            "{} trajectories",
            view.spec["objective"]
                .as_str()
                .unwrap_or_default()
                .to_uppercase()
        );
        solve_bars.push(bar(&progress, view.progress.total as u64, &label));
    }
    let mut cells = 0;
    for &id in sweeps {
        cells += sweep::view(&c.db, id).await?.cells.total as u64;
    }
    let trained = bar(&progress, cells, "cells trained");
    let evaluated = bar(&progress, cells, "cells evaluated");
    loop {
        for (&id, b) in datasets.iter().zip(&solve_bars) {
            let p = dataset::view(&c.db, id).await?.progress;
            b.set_position((p.done + p.failed) as u64);
            b.set_message(format!(
                "{} failed, {:.0}/s{}",
                p.failed,
                p.trajectories_per_second,
                p.eta_seconds
                    .map_or(String::new(), |s| format!(", ETA {s:.0} s"))
            ));
        }
        let (mut done, mut running, mut evaluated_cells, mut finished) = (0, 0, 0, true);
        let mut best: Option<sweep::BestCell> = None;
        for &id in sweeps {
            let view = sweep::view(&c.db, id).await?;
            done += view.cells.done + view.cells.failed;
            running += view.cells.running;
            evaluated_cells += view.cells.evaluated;
            finished &= view.state != "running";
            for b in view.best {
                if best
                    .as_ref()
                    .is_none_or(|x| b.test_mae_normalised < x.test_mae_normalised)
                {
                    best = Some(b);
                }
            }
        }
        trained.set_position(done as u64);
        trained.set_message(match best {
            Some(b) => format!(
                "{running} running; best {} {}-{} {} MAE {:.4}",
                b.objective, b.units, b.layers, b.activation, b.test_mae_normalised
            ),
            None => format!("{running} running"),
        });
        evaluated.set_position(evaluated_cells as u64);
        if finished {
            for b in solve_bars.iter().chain([&trained, &evaluated]) {
                b.finish();
            }
            return Ok(());
        }
        tokio::time::sleep(REFRESH).await;
    }
}
