//! `standalone reproduce`: the paper's experiment on this machine at the scale asked for,
//! and a report that sets every figure beside the published one.
//!
//! It is `standalone` with the `paper` preset: the coordinator on its embedded SQLite, the
//! solver threads and a trainer in this process, the dashboard live while it runs. Each
//! objective's dataset and each network's sweep is created once per data directory and
//! found again on the next run, so a stopped run resumes where it was and a finished one
//! only rewrites its report.

pub mod paper;
pub mod report;

use crate::local::{self, Local};
use crate::{Error, Result};
use clap::Args;
use coordinator::Coordinator;
use coordinator::config::ServeArgs;
use coordinator::dataset;
use coordinator::spec::{Body, DatasetSpec, SweepSpec};
use coordinator::store::Db;
use coordinator::sweep::{self, CellOutcome};
use fleet_types::dataset::SplitSpec;
use fleet_types::evaluation::{EquilibriumOutcome, Evaluation};
use fleet_types::mlp::{Activation, MlpSpec};
use fleet_types::model::TrainingReport;
use report::{
    DatasetFacts, EquilibriumFacts, Machine, Measured, NetworkFacts, Report, SubsetSize, Untrained,
    net_name,
};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use trainer::backend::Backend;
use worker::dynamics::{QuadcopterParams, idx};
use worker::ocp::Objective;

/// What a CPU trains at M = 200,000 within the run's time: the paper's reference network
/// in both activations, then the shallower ReLU networks of its optimality table.
pub const DEFAULT_NETS: &str = "100x3:relu,100x3:softplus,100x1:relu,100x2:relu";

#[derive(Debug, Clone, Args)]
pub struct ReproduceArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Objectives to reproduce, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "qoc,toc")]
    pub objectives: Vec<Objective>,
    /// M per objective: one number for every objective, or `qoc=200000,toc=20000`
    /// [default: the paper's 200,000].
    #[arg(long, default_value = "200000")]
    pub trajectories: String,
    /// Networks, `<units>x<layers>:<activation>`, comma-separated, trained in this order.
    #[arg(long, value_delimiter = ',', default_value = DEFAULT_NETS)]
    pub nets: Vec<String>,
    /// Test trajectories flown per network (Algorithm 1's N and the stability flights).
    #[arg(long, default_value_t = DEFAULT_EVALUATION_TRAJECTORIES)]
    pub evaluation_trajectories: usize,
    /// Where the report goes [default: <data-dir>/reproduce].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Trainer backend: flex (CPU) or wgpu (GPU; a build with `--features wgpu`).
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
    /// Solver threads of the in-process worker [default: one per core].
    #[arg(long)]
    pub worker_threads: Option<usize>,
    /// Dataset seeds: each objective's dataset is generated N times from consecutive seeds,
    /// and each network trained on each with its own seed; the report gives every figure as
    /// mean ± standard deviation over them.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=MAX_SEEDS as i64))]
    pub seeds: u32,
    /// Exit once the report is written instead of keeping the dashboard up.
    #[arg(long)]
    pub exit_when_done: bool,
    /// Write the report from what the data directory holds now, without starting the
    /// pipeline or waiting for it: for a run going on in another process, or one stopped part
    /// way. Networks not yet trained are left out, and the report says which.
    #[arg(long, conflicts_with = "exit_when_done")]
    pub report_only: bool,
}

/// Most dataset seeds one run may ask for: each is a whole dataset per objective.
pub const MAX_SEEDS: u32 = 10;

/// The validated request.
#[derive(Debug, Clone, PartialEq)]
struct Plan {
    datasets: Vec<(Objective, u64)>,
    nets: Vec<MlpSpec>,
    seeds: u32,
    evaluation_trajectories: usize,
    backend: Backend,
}

impl Plan {
    /// The command as a user types it for this plan: the program's name, not its path, and
    /// none of this machine's directories or addresses, so that a report reads the same
    /// wherever it was run.
    fn command_line(&self, report_only: bool) -> String {
        let mut words = vec!["standalone reproduce".to_owned()];
        if report_only {
            words.push("--report-only".into());
        }
        let objectives: Vec<String> = self.datasets.iter().map(|(o, _)| o.to_string()).collect();
        words.push(format!("--objectives {}", objectives.join(",")));
        let counts: Vec<u64> = self.datasets.iter().map(|(_, m)| *m).collect();
        if counts.iter().all(|m| *m == counts[0]) {
            words.push(format!("--trajectories {}", counts[0]));
        } else {
            let each: Vec<String> = self
                .datasets
                .iter()
                .map(|(o, m)| format!("{o}={m}"))
                .collect();
            words.push(format!("--trajectories {}", each.join(",")));
        }
        let nets: Vec<String> = self
            .nets
            .iter()
            .map(|n| format!("{}x{}:{}", n.units, n.layers, n.activation))
            .collect();
        if nets.join(",") != DEFAULT_NETS {
            words.push(format!("--nets {}", nets.join(",")));
        }
        if self.seeds > 1 {
            words.push(format!("--seeds {}", self.seeds));
        }
        if self.evaluation_trajectories != DEFAULT_EVALUATION_TRAJECTORIES {
            words.push(format!(
                "--evaluation-trajectories {}",
                self.evaluation_trajectories
            ));
        }
        if self.backend != Backend::Flex {
            words.push(format!("--backend {}", self.backend));
        }
        words.join(" ")
    }

    /// Every (seed, objective, M) dataset of the run, seed-major.
    fn seeded_datasets(&self) -> impl Iterator<Item = (u32, Objective, u64)> + '_ {
        (0..self.seeds).flat_map(|s| self.datasets.iter().map(move |&(o, m)| (s, o, m)))
    }
}

/// Algorithm 1's N by default.
const DEFAULT_EVALUATION_TRAJECTORIES: usize = 100;

fn plan(args: &ReproduceArgs, max_trajectories: u64) -> Result<Plan> {
    if args.objectives.is_empty() {
        return Err(Error::invalid(
            "objectives",
            "name at least one of qoc, toc",
        ));
    }
    let mut objectives = args.objectives.clone();
    objectives.dedup();
    let trajectories = parse_trajectories(&args.trajectories, &objectives, max_trajectories)?;
    let mut nets: Vec<MlpSpec> = Vec::new();
    for (i, text) in args.nets.iter().enumerate() {
        let net = parse_net(text).map_err(|reason| Error::invalid(format!("nets[{i}]"), reason))?;
        if nets.contains(&net) {
            return Err(Error::invalid(
                format!("nets[{i}]"),
                format!("{text} is listed twice"),
            ));
        }
        nets.push(net);
    }
    if nets.is_empty() {
        return Err(Error::invalid("nets", "name at least one network"));
    }
    if args.evaluation_trajectories == 0 {
        return Err(Error::invalid(
            "evaluation-trajectories",
            "must be at least 1",
        ));
    }
    Ok(Plan {
        datasets: objectives.into_iter().zip(trajectories).collect(),
        nets,
        seeds: args.seeds,
        evaluation_trajectories: args.evaluation_trajectories,
        backend: args.backend,
    })
}

/// `200000` for all, or `qoc=200000,toc=20000` with every objective named once.
fn parse_trajectories(text: &str, objectives: &[Objective], max: u64) -> Result<Vec<u64>> {
    let field = "trajectories";
    let count = |s: &str| -> Result<u64> {
        s.trim()
            .parse::<u64>()
            .ok()
            .filter(|m| (3..=max).contains(m))
            .ok_or_else(|| {
                Error::invalid(
                    field,
                    format!("{s:?} is not a number of trajectories in 3..={max}"),
                )
            })
    };
    if !text.contains('=') {
        let m = count(text)?;
        return Ok(vec![m; objectives.len()]);
    }
    let mut given: Vec<(Objective, u64)> = Vec::new();
    for part in text.split(',') {
        let (name, m) = part
            .split_once('=')
            .ok_or_else(|| Error::invalid(field, format!("{part:?} is not <objective>=<M>")))?;
        let objective: Objective = name
            .trim()
            .parse()
            .map_err(|e: worker::WorkerError| Error::invalid(field, e.to_string()))?;
        if given.iter().any(|(o, _)| *o == objective) {
            return Err(Error::invalid(field, format!("{objective} is given twice")));
        }
        given.push((objective, count(m)?));
    }
    objectives
        .iter()
        .map(|o| {
            given
                .iter()
                .find(|(g, _)| g == o)
                .map(|(_, m)| *m)
                .ok_or_else(|| Error::invalid(field, format!("no M for {o}")))
        })
        .collect()
}

/// `100x3:relu`.
fn parse_net(text: &str) -> std::result::Result<MlpSpec, String> {
    let bad = || format!("{text:?} is not <units>x<layers>:<activation>, e.g. 100x3:relu");
    let (shape, activation) = text.trim().split_once(':').ok_or_else(bad)?;
    let (units, layers) = shape.split_once('x').ok_or_else(bad)?;
    let spec = MlpSpec {
        units: units.parse().map_err(|_| bad())?,
        layers: layers.parse().map_err(|_| bad())?,
        activation: activation
            .parse::<Activation>()
            .map_err(|e| e.to_string())?,
    };
    spec.validate().map_err(|e| e.to_string())?;
    Ok(spec)
}

pub async fn run(args: ReproduceArgs) -> Result<()> {
    let started = Instant::now();
    let plan = plan(&args, args.serve.max_trajectories)?;
    if args.report_only {
        return report_now(&args, &plan).await;
    }
    let local = Local::start(args.serve.clone(), args.worker_threads, args.backend).await?;
    let c = local.coordinator.clone();
    let data_dir = local.data_dir.clone();
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| data_dir.join("reproduce"));
    let (link, threads) = (local.link(), local.threads);
    let pipeline = async move {
        let mut datasets = Vec::new();
        for (seed, objective, m) in plan.seeded_datasets() {
            datasets.push((seed, find_or_create_dataset(&c, objective, m, seed).await?));
        }
        let mut sweeps = Vec::new();
        for seed in 0..plan.seeds {
            let ids = ids_of_seed(&datasets, seed);
            for net in &plan.nets {
                let spec = sweep_spec(net, &ids, seed, plan.evaluation_trajectories)?;
                let id = match sweep::find(&c.db, &spec).await? {
                    Some(id) => id,
                    None => sweep::create(&c.db, &spec).await?,
                };
                sweeps.push(Planned {
                    net: *net,
                    seed,
                    sweep_id: Some(id),
                    split: spec.settings().split,
                });
            }
        }
        let ids: Vec<i64> = datasets.iter().map(|(_, id)| *id).collect();
        let sweep_ids: Vec<i64> = sweeps.iter().filter_map(|p| p.sweep_id).collect();
        println!(
            "reproduce: datasets {ids:?} ({}{}), one sweep per network and seed {sweep_ids:?} ({}); {threads} solver threads and a {} trainer in this process",
            plan.datasets
                .iter()
                .map(|(o, m)| format!("{o} M = {m}"))
                .collect::<Vec<_>>()
                .join(", "),
            if plan.seeds > 1 {
                format!(", {} seeds", plan.seeds)
            } else {
                String::new()
            },
            plan.nets
                .iter()
                .map(|n| n.to_string())
                .collect::<Vec<_>>()
                .join(", "),
            args.backend
        );
        println!("dashboard: {link}");
        local::watch(&c, &ids, &sweep_ids).await?;
        let run = Run {
            db: &c.db,
            data_dir: &data_dir,
            command: plan.command_line(false),
            machine: machine(args.backend),
            wall_s: started.elapsed().as_secs_f64(),
            seeds: plan.seeds,
        };
        let report = gather(&run, &datasets, &sweeps, &out).await?;
        write(&report, &out)
    };
    local.run(pipeline, args.exit_when_done).await
}

/// One network of the plan on one seed's datasets, and its sweep where there is one.
#[derive(Debug, Clone)]
struct Planned {
    net: MlpSpec,
    seed: u32,
    sweep_id: Option<i64>,
    /// How its cells split their dataset.
    split: SplitSpec,
}

/// What a report is gathered from, beside the datasets and sweeps.
struct Run<'a> {
    db: &'a Db,
    data_dir: &'a Path,
    command: String,
    machine: Machine,
    wall_s: f64,
    seeds: u32,
}

/// The dataset ids of one seed, in the plan's objective order.
fn ids_of_seed(datasets: &[(u32, i64)], seed: u32) -> Vec<i64> {
    datasets
        .iter()
        .filter(|(s, _)| *s == seed)
        .map(|(_, id)| *id)
        .collect()
}

/// `--report-only`: the report of the plan's datasets and sweeps as the data directory holds
/// them, read without starting anything. The wall time is from the first dataset's creation.
async fn report_now(args: &ReproduceArgs, plan: &Plan) -> Result<()> {
    let data_dir = &args.serve.data_dir;
    let path = coordinator::paths::database(data_dir);
    if !path.is_file() {
        return Err(Error::invalid(
            "data-dir",
            format!("{} has no coordinator database", data_dir.display()),
        ));
    }
    let db = Db::open(&path).await?;
    let mut datasets = Vec::new();
    for (seed, objective, m) in plan.seeded_datasets() {
        let spec = dataset_spec(objective, m, seed, args.serve.max_trajectories)?;
        let id = dataset::find(&db, &spec).await?.ok_or_else(|| {
            Error::invalid(
                "trajectories",
                format!("{} has no {objective} dataset of M = {m} and seed {}: run reproduce without --report-only first", data_dir.display(), spec.seed),
            )
        })?;
        datasets.push((seed, id));
    }
    let mut sweeps = Vec::new();
    for seed in 0..plan.seeds {
        let ids = ids_of_seed(&datasets, seed);
        for net in &plan.nets {
            let spec = sweep_spec(net, &ids, seed, plan.evaluation_trajectories)?;
            sweeps.push(Planned {
                net: *net,
                seed,
                sweep_id: sweep::find_including_cancelled(&db, &spec).await?,
                split: spec.settings().split,
            });
        }
    }
    let mut first = i64::MAX;
    for &(_, id) in &datasets {
        first = first.min(dataset::view(&db, id).await?.created_at_ms);
    }
    // A finished run is timed to its last sweep's end, so that a report rewritten later says
    // how long the run took; one still going, to now.
    let mut last = Some(i64::MIN);
    for p in &sweeps {
        let finished = match p.sweep_id {
            Some(id) => sweep::view(&db, id).await?.finished_at,
            None => None,
        };
        last = last.zip(finished).map(|(a, b)| a.max(b));
    }
    let end = last
        .filter(|_| !sweeps.is_empty())
        .unwrap_or_else(coordinator::store::now_ms);
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| data_dir.join("reproduce"));
    let run = Run {
        db: &db,
        data_dir,
        command: plan.command_line(true),
        machine: machine(args.backend),
        wall_s: (end - first) as f64 / 1e3,
        seeds: plan.seeds,
    };
    let report = gather(&run, &datasets, &sweeps, &out).await?;
    write(&report, &out)
}

fn machine(backend: Backend) -> Machine {
    Machine {
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        cpu: cpu_model(),
        backend: backend.to_string(),
        gpu: match backend {
            Backend::Flex => "none".into(),
            Backend::Wgpu => "wgpu default device".into(),
        },
    }
}

fn write(report: &Report, out: &Path) -> Result<()> {
    let files = report.write(out)?;
    println!("\n{}", report.to_markdown());
    println!(
        "wrote {}",
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// The dataset of the `paper` preset with M trajectories, drawn from the preset's seed plus
/// `seed`: seed 0 is the preset's own dataset.
fn dataset_spec(
    objective: Objective,
    m: u64,
    seed: u32,
    max_trajectories: u64,
) -> Result<DatasetSpec> {
    let body = json!({"preset": "paper", "objective": objective.to_string(), "trajectories": m});
    let mut spec = Body::<DatasetSpec>::parse(body.to_string().as_bytes(), &max_trajectories)?.spec;
    spec.seed += u64::from(seed);
    Ok(spec)
}

/// The dataset of the `paper` preset with M trajectories and this seed: the one this data
/// directory already has (not cancelled), or a new one.
async fn find_or_create_dataset(
    c: &Arc<Coordinator>,
    objective: Objective,
    m: u64,
    seed: u32,
) -> Result<i64> {
    let spec = dataset_spec(objective, m, seed, c.config.max_trajectories)?;
    Ok(match dataset::find(&c.db, &spec).await? {
        Some(id) => id,
        None => dataset::create(&c.db, &spec).await?,
    })
}

/// One network's sweep over one seed's datasets, with the `paper` preset's training and the
/// preset's network seed plus `seed`: seed 0 is the sweep a one-seed run has always made.
fn sweep_spec(
    net: &MlpSpec,
    datasets: &[i64],
    seed: u32,
    evaluation_trajectories: usize,
) -> Result<SweepSpec> {
    let name = match seed {
        0 => format!("reproduce {net}"),
        s => format!("reproduce {net} seed {s}"),
    };
    let body = json!({
            "preset": "paper",
            "name": name,
            "datasets": datasets,
            "grid": {"units": [net.units], "layers": [net.layers], "activations": [net.activation.to_string()]},
            "evaluation": {"trajectories": evaluation_trajectories},
    });
    let mut spec = Body::<SweepSpec>::parse(body.to_string().as_bytes(), &u64::MAX)?.spec;
    spec.training.seed += u64::from(seed);
    Ok(spec)
}

/// The report from what the database holds for the run's datasets and the sweep of each
/// planned network (`None` where there is none); the range tests' curves are written beside
/// it in `out`.
async fn gather(
    run: &Run<'_>,
    datasets: &[(u32, i64)],
    sweeps: &[Planned],
    out: &Path,
) -> Result<Report> {
    let mut facts = Vec::new();
    for &(seed, id) in datasets {
        facts.push(dataset_facts(run, seed, id).await?);
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut networks: Vec<(NetworkFacts, Measured)> = Vec::new();
    let mut untrained = Vec::new();
    for planned in sweeps {
        let name = net_name(
            planned.net.units,
            planned.net.layers,
            &planned.net.activation.to_string(),
        );
        let Some(sweep_id) = planned.sweep_id else {
            untrained.extend(
                facts
                    .iter()
                    .filter(|d| d.seed == planned.seed)
                    .map(|d| Untrained {
                        objective: d.objective.clone(),
                        network: name.clone(),
                        seed: planned.seed,
                        sweep_id: None,
                        state: "not started".into(),
                        epochs: 0,
                        last_error: None,
                    }),
            );
            continue;
        };
        for row in sweep::outcomes(run.db, sweep_id).await? {
            let objective = facts
                .iter()
                .find(|d| d.id == row.dataset_id)
                .map_or_else(String::new, |d| d.objective.clone());
            let Some(text) = row.report.as_deref() else {
                untrained.push(Untrained {
                    objective,
                    network: name.clone(),
                    seed: planned.seed,
                    sweep_id: Some(sweep_id),
                    state: row.state,
                    epochs: row.epochs,
                    last_error: row.last_error,
                });
                continue;
            };
            let evaluation = stored_evaluation(sweep_id, &row);
            networks.push(network(
                planned,
                &row,
                text,
                &objective,
                evaluation.as_ref(),
                out,
            )?);
        }
    }
    fill_target_ranges(run, &mut facts, &networks)?;
    let widths = control_bound_widths();
    let comparisons = Report::compare(&networks, widths);
    Ok(Report {
        command: run.command.clone(),
        machine: run.machine.clone(),
        wall_s: run.wall_s,
        seeds: run.seeds,
        control_bound_widths: widths,
        datasets: facts,
        networks: networks.into_iter().map(|(n, _)| n).collect(),
        untrained,
        comparisons,
    })
}

/// The widths of the paper's control bounds, F ∈ [0, F_max] (N) and ω ∈ [−ω_max, ω_max]
/// (rad/s): the range of the normalised MAE that is the same for every dataset.
fn control_bound_widths() -> [f64; 2] {
    let p = QuadcopterParams::default();
    [p.thrust_max, 2.0 * p.omega_max]
}

async fn dataset_facts(run: &Run<'_>, seed: u32, id: i64) -> Result<DatasetFacts> {
    let view = dataset::view(run.db, id).await?;
    let p = &view.progress;
    Ok(DatasetFacts {
        id,
        seed,
        dataset_seed: view.spec.seed,
        objective: view.spec.objective.to_string(),
        trajectories: p.total,
        nodes: view.spec.nodes,
        converged: p.done,
        failed: p.failed,
        converged_fraction: p.done as f64 / p.total.max(1) as f64,
        // From the first result, not from creation: the seeds' datasets are all created at
        // the start and each waits for the one before it.
        generation_s: view
            .finished_at_ms
            .map(|f| (f - view.first_done_at_ms.unwrap_or(view.created_at_ms)) as f64 / 1e3),
        target_ranges: Vec::new(),
    })
}

/// Each dataset's target ranges and where their extremes lie: from the training summary of
/// a network trained on it, or, for networks trained before summaries recorded them, from
/// the dataset's shards split as the paper preset splits them.
fn fill_target_ranges(
    run: &Run<'_>,
    facts: &mut [DatasetFacts],
    networks: &[(NetworkFacts, Measured)],
) -> Result<()> {
    for d in facts.iter_mut() {
        let trained: Vec<&NetworkFacts> = networks
            .iter()
            .map(|(n, _)| n)
            .filter(|n| n.dataset_id == d.id)
            .collect();
        if trained.is_empty() {
            continue;
        }
        if let Some(n) = trained.iter().find(|n| !n.target_ranges.is_empty()) {
            d.target_ranges = n.target_ranges.clone();
            continue;
        }
        let dir = coordinator::paths::dataset_dir(run.data_dir, d.id);
        // The paper's datasets are the quadcopter's; their objective is whatever the shards say.
        let expected = trainer::dataset::Expected::new(worker::problem::DEFAULT, None);
        let data = trainer::dataset::Dataset::from_shards(&dir, &trained[0].split, &expected)?;
        d.target_ranges = data.summary().target_ranges.clone();
    }
    Ok(())
}

/// A cell's stored evaluation, or `None` (logged) where it does not read.
fn stored_evaluation(sweep_id: i64, row: &CellOutcome) -> Option<Evaluation> {
    row.evaluation.as_deref().and_then(|e| {
        serde_json::from_str(e)
            .map_err(|error| {
                tracing::warn!(
                    sweep_id,
                    units = row.units,
                    layers = row.layers,
                    activation = %row.activation,
                    %error,
                    "stored evaluation does not read; left out of the report"
                )
            })
            .ok()
    })
}

fn network(
    planned: &Planned,
    row: &CellOutcome,
    report_json: &str,
    objective: &str,
    evaluation: Option<&Evaluation>,
    out: &Path,
) -> Result<(NetworkFacts, Measured)> {
    // The stored report is the trainer's with its history moved to cell_epochs.
    let mut value: Value = serde_json::from_str(report_json)
        .map_err(|e| Error::internal(format!("stored training report: {e}")))?;
    value["history"] = json!([]);
    let report: TrainingReport = serde_json::from_value(value)
        .map_err(|e| Error::internal(format!("stored training report: {e}")))?;
    let pre = &report.preprocessing;
    let target_range = [0, 1].map(|c| pre.target_std[c] * (pre.target_max[c] - pre.target_min[c]));
    let lr_curve = match &report.lr_finder {
        Some(finding) => {
            let seed = match planned.seed {
                0 => String::new(),
                s => format!("-seed{s}"),
            };
            let name = format!(
                "lr-{objective}-{}x{}-{}{seed}.csv",
                row.units, row.layers, row.activation
            );
            let mut csv = String::from("lr,loss,smoothed\r\n");
            for p in &finding.curve {
                csv.push_str(&format!("{},{},{}\r\n", p.lr, p.loss, p.smoothed));
            }
            let path = out.join(&name);
            std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
            Some(name)
        }
        None => None,
    };
    let d = &report.dataset;
    let size = |s: &fleet_types::dataset::SubsetSummary| SubsetSize {
        trajectories: s.trajectories,
        pairs: s.pairs,
    };
    let widths = control_bound_widths();
    let mut measured: Measured = vec![
        ("mae_normalised".into(), report.test.mae_normalised),
        ("mae_u1".into(), report.test.mae_physical[0]),
        ("mae_u2".into(), report.test.mae_physical[1]),
        (
            report::MAE_BOUNDS.into(),
            report::normalised_by(
                [report.test.mae_physical[0], report.test.mae_physical[1]],
                widths,
            ),
        ),
    ];
    let mut never_entered = Vec::new();
    let mut stability_horizon_s = None;
    let mut equilibrium = None;
    if let Some(e) = evaluation {
        if let Some(spread) = &e.optimality.relative_error {
            measured.push(("optimality_pct".into(), 100.0 * spread.mean));
        }
        if let EquilibriumOutcome::Found(eq) = &e.equilibrium {
            measured.push(("equilibrium_distance_m".into(), eq.distance_from_target));
            equilibrium = Some(EquilibriumFacts {
                position: [eq.state[idx::X], eq.state[idx::Z]],
                hover_thrust: QuadcopterParams::default().hover_thrust(),
                control_at_target: eq.control_at_target,
                final_control_mean: d.final_control.as_ref().map(|f| [f.mean[0], f.mean[1]]),
                slowest_decay_rate: eq.slowest_decay_rate,
            });
        }
        if let Some(s) = &e.stability {
            stability_horizon_s = Some(s.horizon);
            for r in &s.radii {
                never_entered.push((r.radius, r.never_entered));
                if let Some(t) = &r.time {
                    measured.push((format!("stability_time_s_r{:e}", r.radius), t.mean));
                }
            }
        }
    }
    let facts = NetworkFacts {
        objective: objective.to_owned(),
        seed: planned.seed,
        dataset_id: row.dataset_id,
        tries: report.tries.clone(),
        target_ranges: d.target_ranges.clone(),
        split: planned.split.clone(),
        activation: row.activation.clone(),
        units: row.units as usize,
        layers: row.layers as usize,
        train: size(&d.train),
        validation: size(&d.validation),
        test: size(&d.test),
        target_range,
        plateau_min_delta: report.settings.plateau_min_delta,
        epochs: row.epochs as usize,
        best_epoch: report.best_epoch,
        stop_reason: serde_json::to_value(report.stop_reason)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default(),
        steepest_lr: report.lr_finder.as_ref().map(|f| f.steepest_lr),
        initial_lr: report.initial_learning_rate,
        lr_curve,
        training_s: row.training_s,
        evaluation_s: row.evaluation_s,
        evaluated_trajectories: evaluation.map_or(0, |e| e.trajectory_ids.len()),
        never_entered,
        stability_horizon_s,
        equilibrium,
    };
    Ok((facts, measured))
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}
