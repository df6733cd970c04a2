//! `standalone`: the whole pipeline on one machine with one command. The
//! coordinator on its embedded SQLite, solver workers on every core and a CPU trainer, all
//! in this process (the same fleet code that runs across machines, over loopback gRPC);
//! it submits a preset's datasets (one per objective of the problem: the quadcopter's QOC and
//! TOC by default) and a sweep over them, shows progress, and prints the paper's tables when
//! the sweep is evaluated.

use crate::{Error, Result};
use clap::Args;
use coordinator::config::ServeArgs;
use coordinator::dataset;
use coordinator::spec::{Body, DatasetSpec, SweepSpec};
use coordinator::sweep;
use coordinator::tables::{self, Kind};
use coordinator::{Addresses, Coordinator, InProcess, preset};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::future::Future;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use trainer::backend::Backend;

#[derive(Debug, Clone, Args)]
pub struct StandaloneArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// What to run: demo (minutes on a laptop), paper (the paper's full setup), or a
    /// problem's dataset: cartpole-20k, planar-quadrotor-20k, quadrotor3d-20k.
    #[arg(long, env = "COORDINATOR_PRESET", default_value = "demo")]
    pub preset: String,
    /// The problem of the datasets (`worker problems`), one dataset per objective of it;
    /// by default the preset's, or the quadcopter.
    #[arg(long, env = "COORDINATOR_PROBLEM")]
    pub problem: Option<String>,
    /// Solver threads of the in-process worker [default: one per core].
    #[arg(long, env = "COORDINATOR_WORKER_THREADS")]
    pub worker_threads: Option<usize>,
    /// Exit once the tables are printed instead of keeping the dashboard up.
    #[arg(long)]
    pub exit_when_done: bool,
}

/// How often the progress bars are refreshed.
const REFRESH: Duration = Duration::from_millis(500);

/// How long the in-process fleet gets to leave: each of the worker's two goodbye calls is
/// bounded by `worker::fleet::LEAVE_TIMEOUT`, the trainer's one by its own.
const FLEET_LEAVE: Duration = Duration::from_secs(12);
/// How long the servers get to finish the requests in progress once the fleet has left.
const SERVERS_STOP: Duration = Duration::from_secs(5);

pub async fn run(args: StandaloneArgs) -> Result<()> {
    let plan = Plan::new(&args.preset, args.problem.as_deref())?;
    let local = Local::start(args.serve, args.worker_threads, Backend::Flex).await?;
    let (c, data_dir) = (local.coordinator.clone(), local.data_dir.clone());
    let (dashboard, link, threads) = (local.dashboard.clone(), local.link(), local.threads);
    let pipeline = async move {
        let (datasets, sweep_id) = resume_or_submit(&c, &data_dir, &plan).await?;
        let listed: Vec<String> = datasets
            .iter()
            .zip(&plan.objectives)
            .map(|(id, objective)| format!("{id} ({objective})"))
            .collect();
        println!(
            "preset {} ({}): datasets {}, sweep {sweep_id}; {threads} solver threads and a CPU trainer in this process",
            plan.preset,
            plan.problem,
            listed.join(", ")
        );
        println!("dashboard: {link}");
        watch(&c, &datasets, &[sweep_id]).await?;
        for kind in [Kind::Mae, Kind::Optimality, Kind::Stability] {
            let table = tables::build(&c.db, sweep_id, kind).await?;
            println!("\n{}", table.to_markdown());
        }
        println!(
            "tables as CSV or JSON: {dashboard}api/v1/sweeps/{sweep_id}/tables/{{mae,optimality,stability,profiles}}?format=csv"
        );
        Ok(())
    };
    local.run(pipeline, args.exit_when_done).await
}

/// The coordinator, a solver worker and a trainer in this process, the one signal listener
/// that stops them, and the order they stop in: what `standalone` and `reproduce` share.
pub struct Local {
    pub coordinator: Arc<Coordinator>,
    pub data_dir: PathBuf,
    /// The dashboard's URL.
    pub dashboard: String,
    pub threads: usize,
    token: Option<String>,
    signal: watch::Receiver<bool>,
    stop_fleet: watch::Sender<bool>,
    fleet: Vec<std::thread::JoinHandle<()>>,
    served: InProcess,
}

impl Local {
    pub async fn start(
        serve: ServeArgs,
        worker_threads: Option<usize>,
        backend: Backend,
    ) -> Result<Self> {
        if worker_threads == Some(0) {
            return Err(Error::invalid("worker-threads", "must be at least 1"));
        }
        // One listener for the whole process, registered before anything starts: the servers,
        // the worker and the trainer stop when this says so, in an order that loses nothing.
        let signal = fleet_proto::shutdown_flag();
        let mut serve = serve;
        if serve.token.is_none() && serve.token_file.is_none() {
            serve.token_file = Some(own_token(&serve.data_dir)?);
        }
        let config = serve.into_config()?;
        let data_dir = config.data_dir.clone();
        let token = config.token.clone();
        let served = InProcess::start(config, std::future::pending()).await?;
        let (dashboard, grpc) = urls(&served.addresses);
        let token_file = write_token(&data_dir, token.as_deref())?;
        let threads = worker_threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let (stop_fleet, fleet_stop) = watch::channel(false);
        let fleet = spawn_fleet(
            &grpc,
            threads,
            token_file,
            data_dir.join("trainer-cache"),
            backend,
            fleet_stop,
        );
        Ok(Self {
            coordinator: served.coordinator.clone(),
            data_dir,
            dashboard,
            threads,
            token,
            signal,
            stop_fleet,
            fleet,
            served,
        })
    }

    /// The dashboard's URL with the token in its fragment, which the browser never sends:
    /// the dashboard keeps it and drops it from the address bar.
    pub fn link(&self) -> String {
        match &self.token {
            Some(t) => format!("{}#token={}", self.dashboard, fragment_encode(t)),
            None => self.dashboard.clone(),
        }
    }

    /// Runs `pipeline` until it ends or a signal comes; then, unless `exit_when_done`, keeps
    /// the dashboard up until a signal; then stops the fleet and the servers.
    pub async fn run(
        mut self,
        pipeline: impl Future<Output = Result<()>>,
        exit_when_done: bool,
    ) -> Result<()> {
        let outcome = tokio::select! {
            outcome = pipeline => outcome,
            _ = self.signal.wait_for(|stop| *stop) => Ok(()),
        };
        if outcome.is_ok() && !*self.signal.borrow() && !exit_when_done {
            println!(
                "done; the dashboard stays up at {} (ctrl-c to stop)",
                self.dashboard
            );
            let _ = self.signal.wait_for(|stop| *stop).await;
        }
        shut_down(self.stop_fleet, self.fleet, self.served).await?;
        outcome
    }
}

/// Stops the fleet first, while the coordinator still answers, so that the worker submits
/// what it finished and hands back the rest and the trainer hands back its cell; then the
/// servers. Every wait is bounded: a part that does not stop in time is left to the process
/// exit, and its leases expire as they would after a crash.
async fn shut_down(
    stop_fleet: watch::Sender<bool>,
    fleet: Vec<std::thread::JoinHandle<()>>,
    mut served: InProcess,
) -> Result<()> {
    let _ = stop_fleet.send(true);
    let joined = tokio::task::spawn_blocking(move || {
        for member in fleet {
            let _ = member.join();
        }
    });
    if tokio::time::timeout(FLEET_LEAVE, joined).await.is_err() {
        tracing::warn!("the in-process worker or trainer did not stop in time");
    }
    served.stop();
    match tokio::time::timeout(SERVERS_STOP, served.finished()).await {
        Ok(result) => Ok(result?),
        Err(_) => {
            tracing::warn!("requests still open after {SERVERS_STOP:?}; exiting anyway");
            Ok(())
        }
    }
}

/// The token file the in-process fleet reads, when the coordinator has a token.
fn write_token(data_dir: &Path, token: Option<&str>) -> Result<Option<PathBuf>> {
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
fn urls(addresses: &Addresses) -> (String, String) {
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
/// their binaries run them, until `stop` turns true.
fn spawn_fleet(
    grpc: &str,
    threads: usize,
    token_file: Option<PathBuf>,
    cache_dir: PathBuf,
    backend: Backend,
    stop: watch::Receiver<bool>,
) -> Vec<std::thread::JoinHandle<()>> {
    let worker = worker::fleet::FleetArgs {
        coordinator: grpc.to_owned(),
        threads: Some(threads),
        token_file: token_file.clone(),
        host: Some("standalone".into()),
        // Beside the trainer's cache: models a warm-started dataset names.
        model_cache: cache_dir.join("worker-models"),
    };
    let worker_stop = stop.clone();
    let worker = std::thread::spawn(move || {
        if let Err(e) = worker::fleet::run_until(worker, Some(worker_stop)) {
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
    let trainer = std::thread::spawn(move || {
        if let Err(e) = trainer::fleet::run_until(trainer, Some(stop)) {
            tracing::error!(error = %e, "in-process trainer stopped");
        }
    });
    vec![worker, trainer]
}

/// The token file of a standalone run given none: made with a fresh random token at the
/// first start and reused after, so the in-process fleet and the browser share one token and
/// nothing listens unauthenticated.
fn own_token(data_dir: &Path) -> Result<PathBuf> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let path = data_dir.join("standalone.token");
    if path.exists() {
        return Ok(path);
    }
    std::fs::create_dir_all(data_dir).map_err(|e| Error::io(data_dir, e))?;
    let mut bytes = [0u8; 24];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|e| Error::io("/dev/urandom", e))?;
    let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
        .and_then(|mut f| std::io::Write::write_all(&mut f, token.as_bytes()))
        .map_err(|e| Error::io(&path, e))?;
    Ok(path)
}

/// A token as a URL fragment value: unreserved characters as they are, the rest %-escaped.
fn fragment_encode(token: &str) -> String {
    token
        .bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}

/// What a run submits: the preset's datasets of one problem, one per objective (or the one
/// a problem's preset names), and a sweep over them.
#[derive(Debug, Clone, PartialEq)]
struct Plan {
    preset: String,
    problem: String,
    objectives: Vec<String>,
    /// The sweep preset: the run's own where it is one (demo, paper), else demo's grid.
    sweep_preset: &'static str,
}

impl Plan {
    fn new(name: &str, problem: Option<&str>) -> Result<Self> {
        let Some(fields) = preset::dataset(name) else {
            return Err(Error::invalid(
                "preset",
                format!("{name:?} is not one of {}", preset::DATASETS.join(", ")),
            ));
        };
        let own = fields["problem"].as_str();
        if let (Some(own), Some(given)) = (own, problem)
            && own != given
        {
            return Err(Error::invalid(
                "problem",
                format!("preset {name} is a dataset of {own}, not {given}"),
            ));
        }
        let problem = own.or(problem).unwrap_or(worker::problem::DEFAULT);
        let objectives = match fields["objective"].as_str() {
            Some(objective) => vec![objective.to_owned()],
            None => worker::problem::by_name(problem)
                .map_err(coordinator::Error::from)?
                .spec()
                .objectives
                .iter()
                .map(|o| o.name.to_owned())
                .collect(),
        };
        Ok(Self {
            preset: name.to_owned(),
            problem: problem.to_owned(),
            objectives,
            sweep_preset: preset::SWEEPS
                .into_iter()
                .find(|s| *s == name)
                .unwrap_or("demo"),
        })
    }
}

/// Where a standalone run records what it submitted, so that a restart on the same data
/// directory picks the run up instead of submitting it again.
const RUN_FILE: &str = "standalone.json";

/// The datasets and sweep of this data directory's earlier run of the same preset and
/// problem, or a new run's. A run recorded before problems were named is the quadcopter's.
async fn resume_or_submit(
    c: &Arc<Coordinator>,
    data_dir: &Path,
    plan: &Plan,
) -> Result<(Vec<i64>, i64)> {
    let path = data_dir.join(RUN_FILE);
    if let Ok(text) = std::fs::read_to_string(&path) {
        let run: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::invalid("data-dir", format!("{}: {e}", path.display())))?;
        let problem = run["problem"].as_str().unwrap_or(worker::problem::DEFAULT);
        let datasets: Option<Vec<i64>> = run["datasets"]
            .as_array()
            .map(|ids| ids.iter().filter_map(|id| id.as_i64()).collect());
        if run["preset"] == plan.preset.as_str()
            && problem == plan.problem
            && let (Some(datasets), Some(sweep_id)) = (datasets, run["sweep"].as_i64())
            && datasets.len() == plan.objectives.len()
        {
            return Ok((datasets, sweep_id));
        }
        return Err(Error::invalid(
            "data-dir",
            format!(
                "{} holds a run of another preset or problem ({}, {problem}); use another data directory",
                path.display(),
                run["preset"]
            ),
        ));
    }
    let (datasets, sweep_id) = submit(c, plan).await?;
    let run = serde_json::json!({
        "preset": plan.preset,
        "problem": plan.problem,
        "datasets": datasets,
        "sweep": sweep_id,
    });
    let partial = path.with_extension("json.tmp");
    std::fs::write(&partial, run.to_string()).map_err(|e| Error::io(&partial, e))?;
    std::fs::rename(&partial, &path).map_err(|e| Error::io(&path, e))?;
    Ok((datasets, sweep_id))
}

/// The plan's datasets, one per objective, and its sweep over them all.
async fn submit(c: &Arc<Coordinator>, plan: &Plan) -> Result<(Vec<i64>, i64)> {
    let mut datasets = Vec::with_capacity(plan.objectives.len());
    for objective in &plan.objectives {
        let body = serde_json::json!({
            "preset": plan.preset,
            "problem": plan.problem,
            "objective": objective,
        });
        let spec =
            Body::<DatasetSpec>::parse(body.to_string().as_bytes(), &c.config.max_trajectories)?
                .spec;
        datasets.push(dataset::create(&c.db, &spec).await?);
    }
    let body = serde_json::json!({"preset": plan.sweep_preset, "datasets": datasets});
    let spec =
        Body::<SweepSpec>::parse(body.to_string().as_bytes(), &c.config.max_trajectories)?.spec;
    let sweep_id = sweep::create(&c.db, &spec).await?;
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
pub async fn watch(c: &Arc<Coordinator>, datasets: &[i64], sweeps: &[i64]) -> Result<()> {
    let progress = MultiProgress::new();
    let mut solve_bars = Vec::new();
    for &id in datasets {
        let view = dataset::view(&c.db, id).await?;
        let label = format!(
            "{} trajectories",
            view.spec.objective.to_string().to_uppercase()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_is_one_dataset_per_objective_of_its_problem() {
        let demo = Plan::new("demo", None).unwrap();
        assert_eq!(
            (
                demo.problem.as_str(),
                demo.objectives.clone(),
                demo.sweep_preset
            ),
            (
                "quadcopter",
                vec!["qoc".to_owned(), "toc".to_owned()],
                "demo"
            )
        );
        let cartpole = Plan::new("demo", Some("cartpole")).unwrap();
        assert_eq!(cartpole.objectives, vec!["energy-time".to_owned()]);
        let preset = Plan::new("quadrotor3d-20k", None).unwrap();
        assert_eq!(
            (
                preset.problem.as_str(),
                preset.objectives.len(),
                preset.sweep_preset
            ),
            ("quadrotor3d", 1, "demo")
        );
        assert_eq!(
            Plan::new("quadrotor3d-20k", Some("quadrotor3d")).unwrap(),
            preset
        );
    }

    #[test]
    fn a_plan_that_cannot_be_run_names_its_flag() {
        for (preset, problem, field) in [
            ("huge", None, "preset"),
            ("cartpole-20k", Some("quadcopter"), "problem"),
            ("demo", Some("rocket"), "problem"),
        ] {
            match Plan::new(preset, problem) {
                Err(Error::Coordinator(coordinator::Error::Invalid { field: got, .. })) => {
                    assert_eq!(got, field)
                }
                other => panic!("{preset} {problem:?}: {other:?}"),
            }
        }
    }
}
