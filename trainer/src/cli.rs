//! `trainer train` (one cell on local shards, with a progress bar), `trainer evaluate` (the
//! paper's flown metrics of an exported model), `trainer bench`, and with `--coordinator`
//! (no subcommand) the training fleet's service mode.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use crate::backend::Backend;
use crate::bench::throughput;
use crate::dataset::{Dataset, Expected, SplitSpec, Subset};
use crate::error::{Result, TrainerError};
use crate::export;
use crate::mlp::{Activation, MlpSpec};
use crate::preprocessing::{PairOptions, PreparedDataset};
use crate::training::{LearningRate, TrainEvent, TrainSettings, train_cell};
use fleet_types::evaluation::gcimopt::{self, ProtocolReport, ProtocolSettings};
use fleet_types::evaluation::law::NetworkLaw;
use fleet_types::evaluation::{EquilibriumOutcome, Evaluation, EvaluationSettings};
use fleet_types::lr_finder::LrFinderSettings;
use worker::problem::{self, Goal};

#[derive(Debug, Parser)]
#[command(
    name = "trainer",
    version,
    about = "Trains MLP state-feedback policies on trajectory shards",
    long_about = "Trains MLP state-feedback policies on trajectory shards.\n\n\
        With --coordinator (and no subcommand) it joins the training fleet: it pulls the cells \
        of sweeps from the coordinator, trains and evaluates them, and uploads the results.",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub fleet: Option<crate::fleet::FleetArgs>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train one network on a directory of sealed shards and export it.
    Train(TrainArgs),
    /// Fly an exported model on its dataset's test trajectories: relative optimality
    /// (Algorithm 1), equilibrium, stability time, control profiles and smoothness; or, with
    /// `--protocol gcimopt`, on GCImOpt's fresh tasks against their reference optima.
    Evaluate(EvaluateArgs),
    /// Print training throughput (samples/s) for the 100-3 (ReLU and softplus) and 1000-10 networks.
    Bench(BenchArgs),
    /// Run the learning-rate range test alone and print its curve and choice.
    LrFind(LrFindArgs),
}

/// The problem and objective of the shards a command reads.
#[derive(Debug, Args)]
pub struct ProblemArgs {
    /// The problem the shards are of (`worker problems` lists them); every shard's metadata
    /// must name it (shards without metadata are the quadcopter's).
    #[arg(long, default_value = problem::DEFAULT)]
    pub problem: String,
    /// One of the problem's objectives (qoc, toc, energy, ...); the shards' metadata must
    /// name it where they name one [default: the shards'].
    #[arg(long)]
    pub objective: Option<String>,
}

impl ProblemArgs {
    fn expected(&self) -> Expected {
        Expected::new(&self.problem, self.objective.as_deref())
    }
}

#[derive(Debug, Args)]
pub struct EvaluateArgs {
    /// Directory of an exported model (model.safetensors + model.json).
    #[arg(long)]
    pub model: PathBuf,
    /// The shards the model was trained on (the paper's protocol only).
    #[arg(long)]
    pub shards: Option<PathBuf>,
    #[command(flatten)]
    pub problem: ProblemArgs,
    /// paper: the dataset's test trajectories (Algorithm 1 and the paper's figures);
    /// gcimopt: GCImOpt's protocol on tasks drawn from the problem's boxes.
    #[arg(long, default_value = "paper")]
    pub protocol: Protocol,
    #[command(flatten)]
    pub gcimopt: GcimoptArgs,
    /// N, test trajectories flown (those with the smallest ids).
    #[arg(long, default_value_t = 100)]
    pub trajectories: usize,
    /// Seed of the train / validation / test split: the one the model was trained with.
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Hermite–Simpson nodes K of the dataset [default: the shards' metadata, else the
    /// objective's].
    #[arg(long)]
    pub nodes: Option<usize>,
    /// Fixed target of the dataset, one value per state of the problem, comma-separated
    /// (the quadcopter's `x,vx,z,vz,theta`) [default: the problem's]; none where the
    /// problem's goals are sampled.
    #[arg(long)]
    pub target: Option<String>,
    /// Worker threads (0 = all).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print the whole evaluation as JSON instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// Which evaluation `trainer evaluate` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    Paper,
    Gcimopt,
}

/// GCImOpt's protocol ([`ProtocolSettings`]; its defaults are GCImOpt's).
#[derive(Debug, Args)]
pub struct GcimoptArgs {
    /// Tasks drawn from the problem's start and goal boxes.
    #[arg(long, default_value_t = ProtocolSettings::default().tasks)]
    pub tasks: usize,
    /// Seed of the tasks.
    #[arg(long, default_value_t = ProtocolSettings::default().seed)]
    pub task_seed: u64,
    /// Intervals of each task's reference optimum.
    #[arg(long, default_value_t = ProtocolSettings::default().intervals)]
    pub intervals: usize,
    /// Longest integrator step (Dop853 under error control), s.
    #[arg(long, default_value_t = ProtocolSettings::default().step)]
    pub step: f64,
    /// Saved times on which arrival is checked.
    #[arg(long, default_value_t = ProtocolSettings::default().samples)]
    pub samples: usize,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Directory holding shard-*.points.parquet and shard-*.trajectories.parquet.
    #[arg(long)]
    pub shards: PathBuf,
    #[command(flatten)]
    pub problem: ProblemArgs,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Epoch cap (early stopping usually ends the run first).
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    /// Output directory for model.safetensors, model.json, model.bpk, training.json
    /// [default: model-<units>-<layers>-<activation>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Initial learning rate; without it the range test picks one.
    #[arg(long)]
    pub learning_rate: Option<f64>,
    #[arg(long, default_value_t = 512)]
    pub batch_size: usize,
    /// Seed of initialisation and shuffling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seed of the train / validation / test split.
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// flex (CPU) or wgpu (GPU; needs a build with `--features wgpu`).
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
    /// GCImOpt's intermediate-goal relabelling: every training node paired with each later
    /// node's state as its goal, drawn batch by batch (needs sampled goals).
    #[arg(long)]
    pub relabel: bool,
    /// GCImOpt's input features as the problem declares them (goal-relative positions,
    /// sin/cos of angles); model.json records them.
    #[arg(long)]
    pub features: bool,
}

/// The network of `train` and `lr-find`.
#[derive(Debug, Args)]
pub struct NetworkArgs {
    #[arg(long, default_value_t = 100)]
    pub units: usize,
    #[arg(long, default_value_t = 3)]
    pub layers: usize,
    /// relu or softplus.
    #[arg(long, default_value = "relu")]
    pub activation: Activation,
}

impl NetworkArgs {
    fn spec(&self) -> MlpSpec {
        MlpSpec {
            units: self.units,
            layers: self.layers,
            activation: self.activation,
        }
    }
}

#[derive(Debug, Args)]
pub struct LrFindArgs {
    /// Directory holding the sealed shards.
    #[arg(long)]
    pub shards: PathBuf,
    #[command(flatten)]
    pub problem: ProblemArgs,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Minibatches of the sweep [default: the finder's own].
    #[arg(long)]
    pub steps: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub split_seed: u64,
    /// Write the curve (lr, loss, smoothed) as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// The problem whose network shape (inputs and controls) is timed.
    #[arg(long, default_value = problem::DEFAULT)]
    pub problem: String,
    /// Samples in the timed epoch of the 100-3 network.
    #[arg(long, default_value_t = 1 << 20)]
    pub small_samples: usize,
    /// Samples in the timed epoch of the 1000-10 network.
    #[arg(long, default_value_t = 100 * 512)]
    pub large_samples: usize,
    #[arg(long, default_value_t = 512)]
    pub batch_size: usize,
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
}

pub fn run(cli: Cli) -> Result<()> {
    match (cli.command, cli.fleet) {
        (Some(Command::Train(args)), _) => train(args),
        (Some(Command::Evaluate(args)), _) => evaluate(args),
        (Some(Command::Bench(args)), _) => bench(args),
        (Some(Command::LrFind(args)), _) => lr_find(args),
        (None, Some(fleet)) => crate::fleet::run(fleet),
        (None, None) => Err(TrainerError::setting(
            "coordinator",
            "give a subcommand (train, evaluate, bench) or --coordinator URL to join a training fleet",
        )),
    }
}

fn train(args: TrainArgs) -> Result<()> {
    let spec = args.network.spec();
    spec.validate()?;
    let settings = TrainSettings {
        batch_size: args.batch_size,
        max_epochs: args.epochs,
        learning_rate: match args.learning_rate {
            Some(lr) => LearningRate::Fixed(lr),
            None => LearningRate::Find(LrFinderSettings::default()),
        },
        seed: args.seed,
        goal_relabelling: args.relabel,
        input_features: args.features,
        ..TrainSettings::default()
    };
    settings.validate()?;
    let device = args.backend.device()?;
    let out = args
        .out
        .unwrap_or_else(|| PathBuf::from(format!("model-{spec}")));

    let spinner =
        ProgressBar::new_spinner().with_message(format!("reading {}", args.shards.display()));
    spinner.enable_steady_tick(Duration::from_millis(120));
    let split = SplitSpec {
        seed: args.split_seed,
        ..SplitSpec::default()
    };
    let dataset = Dataset::from_shards(&args.shards, &split, &args.problem.expected())?;
    spinner.finish_and_clear();
    let s = dataset.summary();
    println!(
        "{} shards, {} trajectories: {} converged, {} excluded {:?}",
        s.shards,
        s.trajectories,
        s.converged,
        s.failed(),
        s.excluded
    );
    println!(
        "pairs: train {} ({} trajectories), validation {} ({}), test {} ({})",
        s.train.pairs,
        s.train.trajectories,
        s.validation.pairs,
        s.validation.trajectories,
        s.test.pairs,
        s.test.trajectories
    );
    let data = PreparedDataset::with_options(dataset, PairOptions::of(&settings))?;
    let columns = data.dataset().columns().clone();
    let train_pairs = data.pairs(Subset::Train);
    if settings.goal_relabelling {
        println!(
            "relabelled training pairs: {} (drawn batch by batch)",
            train_pairs.len()
        );
    }
    let inputs = match &data.preprocessing().features {
        Some(f) => format!("{} as {}", columns.inputs().join(", "), f.names.join(", ")),
        None => columns.inputs().join(", "),
    };
    println!(
        "network {spec} of {} ({inputs} → {}): {} parameters, backend {}",
        columns.problem,
        columns.outputs().join(", "),
        spec.parameters(train_pairs.shape),
        args.backend
    );

    let bar = ProgressBar::hidden();
    let trained = train_cell(&data, &spec, &settings, &device, |event| match event {
        TrainEvent::LrFinderStep { step, steps } => {
            if step == 1 {
                restart(&bar, steps, "range test".into());
            }
            bar.set_position(step as u64);
        }
        TrainEvent::LrFound(finding) => bar.suspend(|| {
            println!(
                "range test: steepest descent at {:.2e}, initial learning rate {:.0e}",
                finding.steepest_lr, finding.suggested_lr
            )
        }),
        TrainEvent::Batch {
            epoch,
            batch,
            batches,
        } => {
            if batch == 1 {
                restart(&bar, batches, format!("epoch {epoch}"));
            }
            bar.set_position(batch as u64);
        }
        TrainEvent::Epoch(m) => bar.suspend(|| {
            println!(
                "epoch {:>3}  train {:.3e}  validation {:.3e}{}  lr {:.1e}  {:.1}s",
                m.epoch,
                m.train_loss,
                m.validation_loss,
                if m.improved { " *" } else { "  " },
                m.learning_rate,
                m.seconds
            )
        }),
        TrainEvent::Retry {
            attempt,
            learning_rate,
        } => bar
            .suspend(|| println!("diverged: try {attempt} from learning rate {learning_rate:.0e}")),
    })?;
    bar.finish_and_clear();

    let t = &trained.test;
    for (i, t) in trained.tries.iter().enumerate() {
        println!(
            "try {} from {:.0e}: {:?} after {} epochs ({}){}",
            i + 1,
            t.learning_rate,
            t.stop_reason,
            t.epochs,
            t.why,
            if t.kept { ", kept" } else { "" }
        );
    }
    println!("best epoch {}", trained.best_epoch);
    let per_control: Vec<String> = columns
        .controls
        .iter()
        .zip(&t.mae_physical)
        .map(|(name, mae)| format!("{name} {mae:.4} {}", unit_of(&columns.problem, name)))
        .collect();
    println!(
        "test MAE ({} pairs): normalised {:.4} | {} | constant predictor {:.4}",
        t.pairs,
        t.mae_normalised,
        per_control.join(" | "),
        t.constant_mae_normalised
    );
    let files = export::save(&trained, &out)?;
    println!(
        "wrote {}, {}, {}, {}",
        files.safetensors.display(),
        files.card.display(),
        files.record.display(),
        files.report.display()
    );
    Ok(())
}

fn lr_find(args: LrFindArgs) -> Result<()> {
    let spec = args.network.spec();
    let finder = LrFinderSettings {
        steps: args.steps.unwrap_or(LrFinderSettings::default().steps),
        ..LrFinderSettings::default()
    };
    let settings = TrainSettings {
        learning_rate: LearningRate::Find(finder.clone()),
        seed: args.seed,
        ..TrainSettings::default()
    };
    let split = SplitSpec {
        seed: args.split_seed,
        ..SplitSpec::default()
    };
    let dataset = Dataset::from_shards(&args.shards, &split, &args.problem.expected())?;
    let data = PreparedDataset::new(dataset)?;
    let device = args.backend.device()?;
    let bar = ProgressBar::hidden();
    let finding =
        crate::training::range_test(&data, &spec, &settings, &finder, &device, |event| {
            if let TrainEvent::LrFinderStep { step, steps } = event {
                if step == 1 {
                    restart(&bar, steps, "range test".into());
                }
                bar.set_position(step as u64);
            }
        })?;
    bar.finish_and_clear();
    if let Some(path) = &args.csv {
        let mut csv = String::from("lr,loss,smoothed\n");
        for p in &finding.curve {
            csv.push_str(&format!("{:e},{:e},{:e}\n", p.lr, p.loss, p.smoothed));
        }
        std::fs::write(path, csv).map_err(|e| TrainerError::io(path, e))?;
    }
    println!(
        "{spec}: {} minibatches, steepest descent at {:.2e}, initial learning rate {:.0e}",
        finding.curve.len(),
        finding.steepest_lr,
        finding.suggested_lr
    );
    Ok(())
}

/// The unit of a problem's control named `name` (empty if neither is known).
fn unit_of(problem: &str, name: &str) -> &'static str {
    problem::by_name(problem)
        .ok()
        .and_then(|p| p.spec().controls.iter().find(|c| c.name == name))
        .map_or("", |c| c.unit)
}

/// The fixed target of `problem`: `text` (one value per state, comma-separated), or the
/// problem's own without it; empty where the problem's goals are sampled, which takes none.
fn parse_target(text: Option<&str>, problem: &str) -> Result<Vec<f64>> {
    let problem =
        problem::by_name(problem).map_err(|e| TrainerError::setting("problem", e.to_string()))?;
    let nx = problem.nx();
    let fixed = match &problem.spec().goal {
        Goal::Fixed { target } => target,
        Goal::Sampled { .. } => {
            return match text {
                None => Ok(Vec::new()),
                Some(_) => Err(TrainerError::setting(
                    "target",
                    format!(
                        "problem {:?} samples a goal per trajectory; it has no fixed target",
                        problem.name()
                    ),
                )),
            };
        }
    };
    let Some(text) = text else {
        return Ok(fixed.clone());
    };
    let values: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| TrainerError::setting("target", format!("{text:?}: {e}")))?;
    if values.len() != nx {
        return Err(TrainerError::setting(
            "target",
            format!(
                "{} values, expected problem {:?}'s {nx}",
                values.len(),
                problem.name()
            ),
        ));
    }
    Ok(values)
}

fn evaluate(args: EvaluateArgs) -> Result<()> {
    let name = &args.problem.problem;
    let target = parse_target(args.target.as_deref(), name)?;
    let card = export::load_card(&args.model)?;
    let law = NetworkLaw::load_for(&args.model, name)?;
    if args.protocol == Protocol::Gcimopt {
        return evaluate_gcimopt(&args, &law, &card.spec().to_string());
    }
    let shards = args.shards.as_ref().ok_or_else(|| {
        TrainerError::setting(
            "shards",
            "the paper's protocol flies the dataset's test trajectories: give its shards",
        )
    })?;
    let split = SplitSpec {
        seed: args.split_seed,
        ..SplitSpec::default()
    };
    let dataset = Dataset::from_shards(shards, &split, &args.problem.expected())?;
    let objective = dataset.objective().map(str::to_owned).ok_or_else(|| {
        TrainerError::setting(
            "objective",
            "the shards name none: give the dataset's objective",
        )
    })?;
    let nodes = match args.nodes.or(dataset.nodes()) {
        Some(nodes) => nodes,
        None => problem::by_name(name)
            .and_then(|p| p.spec().objective(&objective).map(|o| o.nodes))
            .map_err(|e| TrainerError::setting("objective", e.to_string()))?,
    };
    let input = dataset.evaluation_input(&objective, target, nodes)?;
    drop(dataset);
    let settings = EvaluationSettings::default()
        .with_trajectories(args.trajectories)
        .with_threads(args.threads);
    let evaluation = fleet_types::evaluation::evaluate(&law, &input, &settings)?;
    if args.json {
        let json = serde_json::to_string_pretty(&evaluation)
            .map_err(|e| TrainerError::Evaluation(format!("serialising the result: {e}")))?;
        println!("{json}");
    } else {
        print!("{}", summary(&card.spec().to_string(), &evaluation));
    }
    Ok(())
}

/// `trainer evaluate --protocol gcimopt`: the objective is `--objective`, else the problem's
/// only one.
fn evaluate_gcimopt(args: &EvaluateArgs, law: &NetworkLaw, name: &str) -> Result<()> {
    let problem_name = &args.problem.problem;
    let objectives = &problem::by_name(problem_name)
        .map_err(|e| TrainerError::setting("problem", e.to_string()))?
        .spec()
        .objectives;
    let objective = match (&args.problem.objective, objectives.as_slice()) {
        (Some(o), _) => o.clone(),
        (None, [only]) => only.name.to_owned(),
        (None, _) => {
            return Err(TrainerError::setting(
                "objective",
                format!("problem {problem_name:?} has several objectives: name one"),
            ));
        }
    };
    let settings = ProtocolSettings {
        tasks: args.gcimopt.tasks,
        seed: args.gcimopt.task_seed,
        intervals: args.gcimopt.intervals,
        step: args.gcimopt.step,
        samples: args.gcimopt.samples,
        threads: args.threads,
        ..ProtocolSettings::default()
    };
    let report = gcimopt::evaluate(law, problem_name, &objective, &settings)?;
    if args.json {
        let json = serde_json::to_string_pretty(&report)
            .map_err(|e| TrainerError::Evaluation(format!("serialising the result: {e}")))?;
        println!("{json}");
    } else {
        print!("{}", gcimopt_summary(name, &report));
    }
    Ok(())
}

/// The human-readable report of `trainer evaluate --protocol gcimopt`.
pub fn gcimopt_summary(name: &str, r: &ProtocolReport) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let s = &r.settings;
    let _ = writeln!(
        out,
        "{name} on GCImOpt's protocol: {} {} tasks of {} (seed {}), references at {} intervals, flights to {} s (steps ≤ {} s, {} saved times) ({:.1} s)",
        s.tasks,
        r.problem,
        r.objective,
        s.seed,
        s.intervals,
        r.horizon,
        s.step,
        s.samples,
        r.seconds
    );
    let _ = writeln!(
        out,
        "success: {} of {} ({:.2} %), first arrival at or after {} s; {} arrived earlier; {} flights failed",
        r.succeeded,
        s.tasks,
        100.0 * r.success_rate,
        r.not_before_s,
        r.early,
        r.flight_failures
    );
    match &r.cost_error_percent {
        Some(c) => {
            let _ = writeln!(
                out,
                "cost error 100 (J − J*)/J* over {} successes: mean {:.2} %, median {:.2} %, p95 {:.2} %, min {:.2} %",
                c.count,
                c.mean,
                c.median,
                c.percentiles
                    .iter()
                    .find(|p| p.0 == 95.0)
                    .map_or(f64::NAN, |p| p.1),
                c.min
            );
        }
        None => {
            let _ = writeln!(out, "cost error: no successful task with a reference");
        }
    }
    let _ = writeln!(
        out,
        "references not converged: {}; policy {:.2} µs per evaluation, solver {:.1} ms per task ({:.0}× faster)",
        r.reference_failures, r.law_us, r.solve_ms, r.speedup
    );
    // The row of the report table beside GCImOpt's (docs/reproduce/gcimopt-20k).
    let _ = writeln!(
        out,
        "\n| problem | network | tasks | success | cost error mean / median | policy | solver | speedup |\n|---|---|---|---|---|---|---|---|\n| {} | {name} | {} | {:.2} % | {} | {:.2} µs | {:.1} ms | {:.0}× |",
        r.problem,
        s.tasks,
        100.0 * r.success_rate,
        r.cost_error_percent
            .as_ref()
            .map_or("–".into(), |c| format!(
                "{:.2} % / {:.2} %",
                c.mean, c.median
            )),
        r.law_us,
        r.solve_ms,
        r.speedup
    );
    out
}

/// The human-readable report of `trainer evaluate`.
pub fn summary(name: &str, e: &Evaluation) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let o = &e.optimality;
    let _ = writeln!(
        out,
        "{name} on {} {} test trajectories ({:.1} s)",
        o.trajectories, e.objective, e.seconds
    );
    match &o.relative_error {
        Some(s) => {
            let _ = writeln!(
                out,
                "optimality (j^pi - j*)/j* over {}: mean {:.3}%  median {:.3}%  std {:.3}%  [p5 {:.3}%, p95 {:.3}%]  min {:.3}%  max {:.3}%",
                s.count,
                100.0 * s.mean,
                100.0 * s.median,
                100.0 * s.std,
                100.0 * s.percentiles[0].1,
                100.0 * s.percentiles[3].1,
                100.0 * s.min,
                100.0 * s.max
            );
        }
        None => {
            let _ = writeln!(out, "optimality: no trajectory flew and re-solved");
        }
    }
    if !o.failures.is_empty() {
        let _ = writeln!(out, "  {} failed, not averaged:", o.failures.len());
        for f in &o.failures {
            let _ = writeln!(out, "    trajectory {} ({}): {}", f.id, f.stage, f.reason);
        }
    }
    if let Some(s) = &e.success {
        let _ = writeln!(
            out,
            "success (arrived within {} s, not before {} s): {} of {} = {:.2}% ({} early, {} failed to fly)",
            s.horizon,
            s.not_before_s,
            s.succeeded,
            s.flights,
            100.0 * s.rate,
            s.early,
            s.failures.len()
        );
    }
    match &e.equilibrium {
        EquilibriumOutcome::Found(eq) => {
            let _ = writeln!(
                out,
                "equilibrium x = {:.5} m, z = {:.5} m: distance from target {:.4} ({:?}, residual {:.1e})",
                eq.state[0], eq.state[2], eq.distance_from_target, eq.method, eq.residual
            );
        }
        EquilibriumOutcome::NotFound(reason) => {
            let _ = writeln!(out, "equilibrium: not found: {reason}");
        }
    }
    if let Some(s) = &e.stability {
        let _ = writeln!(
            out,
            "stability time (horizon {} s, {} flights, {} failed):",
            s.horizon,
            s.flights,
            s.failures.len()
        );
        for r in &s.radii {
            let mean = r
                .time
                .as_ref()
                .map_or("-".to_string(), |t| format!("{:.3} s", t.mean));
            let _ = writeln!(
                out,
                "  r = {:.0e}: {mean:>9}  (never entered: {})",
                r.radius, r.never_entered
            );
        }
    }
    if let Some(s) = &e.smoothness {
        let controls = problem::by_name(&e.problem).map_or(Vec::new(), |p| {
            p.spec().controls.iter().map(|c| (c.name, c.unit)).collect()
        });
        let _ = writeln!(out, "smoothness of flown controls (dt {} s):", s.dt);
        let figures = s
            .total_variation_per_second
            .iter()
            .zip(&s.mean_squared_second_difference);
        for (c, (tv, mssd)) in figures.enumerate() {
            let (name, unit) = controls.get(c).copied().unwrap_or(("control", ""));
            let _ = writeln!(
                out,
                "  {name}: total variation {tv:.3} {unit}/s; mean squared 2nd difference {mssd:.3e} ({unit})²"
            );
        }
    }
    if let Some(p) = &e.profiles {
        let mid = p.offset.len() / 2;
        let _ = writeln!(
            out,
            "profiles at the target: thrust {:.4} N (hover {:.4} N), pitch rate {:.4} rad/s",
            p.thrust_vs_z[mid], p.hover_thrust, p.pitch_rate_vs_x[mid]
        );
    }
    out
}

fn restart(bar: &ProgressBar, len: usize, message: String) {
    if bar.is_hidden() {
        bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {per_sec} {eta}")
                .expect("static template")
                .progress_chars("=> "),
        );
    }
    bar.reset();
    bar.set_length(len as u64);
    bar.set_message(message);
}

fn bench(args: BenchArgs) -> Result<()> {
    let device = args.backend.device()?;
    println!(
        "backend {}, batch {}, {} CPU threads available",
        args.backend,
        args.batch_size,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    for (units, layers, activation, samples) in [
        (100, 3, Activation::Relu, args.small_samples),
        (100, 3, Activation::Softplus, args.small_samples),
        (1000, 10, Activation::Relu, args.large_samples),
    ] {
        let spec = MlpSpec {
            units,
            layers,
            activation,
        };
        let r = throughput(&args.problem, &spec, samples, args.batch_size, &device)?;
        println!(
            "{units}-{layers} {activation}: {:.0} samples/s ({} samples in {:.2} s)",
            r.samples_per_second, r.samples, r.seconds
        );
    }
    Ok(())
}
