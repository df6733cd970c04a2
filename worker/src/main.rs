use anyhow::Context;
use clap::{Parser, Subcommand};
use std::io::Write;
use worker::cli::{self, BenchBackends, BenchMethods, CaseResult, Method, SolveBackend};
use worker::policy::WarmStart;
use worker::problem::{ObjectiveSpec, Problem};

/// Trajectory optimiser for the registered problems (the default: the 2-D quadcopter of Tailor
/// & Izzo), and the solver fleet's worker.
///
/// With --coordinator (and no subcommand) it joins the fleet: it pulls trajectory jobs from
/// the coordinator and solves them on its threads until stopped.
#[derive(Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    fleet: Option<worker::fleet::FleetArgs>,
}

#[derive(Subcommand)]
enum Command {
    /// Solve optimal control problems and print the trajectories.
    Solve {
        #[command(flatten)]
        task: TaskArgs,
        /// Initial state, comma-separated in the problem's state order (the quadcopter's:
        /// x,vx,z,vz,theta in m, m/s, m, m/s, rad).
        #[arg(
            long,
            conflicts_with = "cases",
            required_unless_present = "cases",
            allow_hyphen_values = true
        )]
        x0: Option<String>,
        /// JSON file: a list of states, or {"cases": [{"id": .., "x0": [..], "target": [..]}]}
        /// as `worker sample --problem` writes it (a case's target overrides --target).
        #[arg(long)]
        cases: Option<String>,
        /// Goal state, in the problem's state order; default: the problem's fixed target (the
        /// quadcopter's origin). A problem whose goals vary needs it, or a target per case.
        #[arg(long, allow_hyphen_values = true)]
        target: Option<String>,
        /// One JSON object per case per line, in input order.
        #[arg(long)]
        json: bool,
        /// Solver threads (cases are solved in parallel, printed in input order).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// QP backend of every SQP iteration (the interior point on the NLP factorises its own
        /// Newton systems); default: the settings' own.
        #[arg(long, value_enum, default_value_t = SolveBackend::Default)]
        qp: SolveBackend,
        /// NLP method of the first try: the SQP, or the interior point on the NLP (the SQP's
        /// ladder follows a failure).
        #[arg(long, value_enum, default_value_t = Method::InteriorPoint)]
        method: Method,
        #[command(flatten)]
        warm: WarmStartArg,
    },
    /// Solve N tasks drawn from the problem's start (and goal) boxes on one thread and print
    /// convergence and timing.
    Bench {
        #[command(flatten)]
        task: TaskArgs,
        #[arg(long, default_value_t = 1000)]
        n: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The SQP's QP backend: structured, clarabel, or both (one after the other, same
        /// cases). The interior point, whose QP backend serves only its fallback ladder, runs
        /// once, with the structured one where both are asked for.
        #[arg(long, value_enum, default_value_t = BenchBackends::Both)]
        qp: BenchBackends,
        /// NLP method of the first try: the interior point on the NLP (the SQP's ladder
        /// follows a failure), the SQP, or both (one after the other, same cases).
        #[arg(long, value_enum, default_value_t = BenchMethods::Both)]
        method: BenchMethods,
        #[arg(long)]
        json: bool,
        /// With a policy: each task solved both cold (from the problem's own first guess) and
        /// from the policy's rollout, alternately, and the two reported side by side.
        #[command(flatten)]
        warm: WarmStartArg,
    },
    /// List the problems (states, controls, objectives, final-time bounds).
    Problems {
        /// One JSON list of the problems' specs.
        #[arg(long)]
        json: bool,
    },
    /// Print N initial states drawn uniformly from the paper's state space, as JSON; with
    /// `--problem`, N start → goal tasks of that problem as a cases file.
    Sample {
        #[arg(long)]
        n: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A registered problem (`worker problems` lists them).
        #[arg(long)]
        problem: Option<String>,
    },
}

/// Which problem, objective and grid a solve or bench is for.
#[derive(clap::Args)]
struct TaskArgs {
    /// A registered problem (`worker problems` lists them).
    #[arg(long, default_value = worker::problem::DEFAULT)]
    problem: String,
    /// One of the problem's objectives; default: its first (the quadcopter's qoc).
    #[arg(long)]
    objective: Option<String>,
    /// Hermite-Simpson nodes K (2K-1 grid points); default: the objective's (the
    /// quadcopter's 30).
    #[arg(long)]
    nodes: Option<usize>,
}

/// `--warm-start MODEL_DIR`.
#[derive(clap::Args)]
struct WarmStartArg {
    /// A trained model's directory (model.json + model.safetensors, as `trainer train`
    /// writes it or the coordinator serves it) of the same problem: each NLP starts from the
    /// policy's closed-loop rollout, the cold start's tries following a failure.
    #[arg(long = "warm-start", value_name = "MODEL_DIR")]
    dir: Option<std::path::PathBuf>,
}

impl WarmStartArg {
    fn load(&self, problem: &dyn Problem) -> anyhow::Result<Option<WarmStart>> {
        self.dir
            .as_deref()
            .map(|dir| WarmStart::load(dir, problem).context("invalid --warm-start"))
            .transpose()
    }
}

impl TaskArgs {
    fn resolve(&self) -> anyhow::Result<(&'static dyn Problem, &'static ObjectiveSpec, usize)> {
        let problem = worker::problem::by_name(&self.problem)?;
        let spec = problem.spec();
        let objective = match &self.objective {
            Some(name) => spec.objective(name)?,
            None => &spec.objectives[0],
        };
        let nodes = self.nodes.unwrap_or(objective.nodes);
        anyhow::ensure!(
            nodes >= 3,
            "invalid --nodes: Hermite-Simpson needs at least 3 nodes, got {nodes}"
        );
        Ok((problem, objective, nodes))
    }
}

fn main() -> anyhow::Result<()> {
    // A reader that stops early (`worker solve ... | head`) closes the pipe: the output it
    // wanted is out, so that ends the run quietly, as it would any Unix tool.
    match run() {
        Err(e) if closed_pipe(&e) => Ok(()),
        other => other,
    }
}

/// Whether `e` is a write to a pipe whose reader has gone.
fn closed_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        let io = match cause.downcast_ref::<worker::WorkerError>() {
            Some(worker::WorkerError::Io { cause, .. }) => Some(cause),
            _ => cause.downcast_ref::<std::io::Error>(),
        };
        io.is_some_and(|io| {
            // serde_json's writes come back as `io::Error::other(serde_json::Error)`.
            let wrapped = io
                .get_ref()
                .and_then(|inner| inner.downcast_ref::<serde_json::Error>())
                .and_then(serde_json::Error::io_error_kind);
            wrapped.unwrap_or(io.kind()) == std::io::ErrorKind::BrokenPipe
        })
    })
}

fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let Some(command) = cli.command else {
        let Some(fleet) = cli.fleet else {
            anyhow::bail!(
                "give a subcommand (solve, bench, sample, problems) or --coordinator URL to join a fleet; see --help"
            );
        };
        return Ok(worker::fleet::run(fleet)?);
    };
    match command {
        Command::Solve {
            task,
            x0,
            cases,
            target,
            json,
            threads,
            qp,
            method,
            warm,
        } => {
            let (problem, objective, nodes) = task.resolve()?;
            let policy = warm.load(problem)?;
            let settings = match qp.backend() {
                None => method.settings(nodes),
                Some(backend) => method.settings(nodes).with_qp_backend(backend),
            };
            let default_target = cli::default_target(problem, target.as_deref())?;
            if x0.is_some() && default_target.is_none() {
                anyhow::bail!(
                    "invalid --target: problem {}'s goals vary, so a solve from --x0 needs one",
                    problem.name()
                );
            }
            let cases = match (x0, cases) {
                (Some(x0), _) => vec![cli::Case {
                    id: None,
                    x0: cli::parse_state(&x0, "--x0", problem)?,
                    target: None,
                }],
                (None, Some(path)) => cli::read_cases(&path, problem)?,
                (None, None) => unreachable!("clap requires --x0 or --cases"),
            };
            let tasks = cli::tasks(&cases, default_target.as_deref())?;
            anyhow::ensure!(threads >= 1, "invalid --threads: must be at least 1");
            let stdout = std::io::stdout();
            let mut out = std::io::BufWriter::new(stdout.lock());
            let emit = |i: usize, s: &worker::ocp::TaskSolution| {
                let written = if json {
                    serde_json::to_writer(&mut out, &CaseResult::new(&cases[i], s))
                        .map_err(std::io::Error::other)
                        .and_then(|_| writeln!(out))
                } else {
                    cli::write_summary_line(&mut out, s)
                };
                written.map_err(|e| worker::WorkerError::io("stdout", e))
            };
            cli::solve_cases(
                problem,
                objective,
                &tasks,
                nodes,
                &settings,
                threads,
                policy.as_ref(),
                emit,
            )?;
            out.flush().context("writing stdout")?;
        }
        Command::Bench {
            task,
            n,
            seed,
            qp,
            method,
            json,
            warm,
        } => {
            let (problem, objective, nodes) = task.resolve()?;
            let policy = warm.load(problem)?;
            let backends = qp.backends();
            let methods = method.methods();
            let runs = methods.iter().flat_map(|&method| {
                let backends = match method {
                    Method::InteriorPoint => &backends[..1],
                    Method::Sqp => &backends[..],
                };
                backends.iter().map(move |&backend| (method, backend))
            });
            for (method, backend) in runs {
                let settings = method.settings(nodes);
                let (text, json_line) = match (&policy, &warm.dir) {
                    (Some(p), Some(dir)) => {
                        let model = dir.display().to_string();
                        let report = cli::bench_warm(
                            problem,
                            objective,
                            n,
                            seed,
                            nodes,
                            &settings,
                            backend,
                            (p, &model),
                        );
                        (report.to_string(), serde_json::to_string(&report)?)
                    }
                    _ => {
                        let report =
                            cli::bench(problem, objective, n, seed, nodes, &settings, backend);
                        (report.to_string(), serde_json::to_string(&report)?)
                    }
                };
                if json {
                    println!("{json_line}");
                } else {
                    print!("{text}");
                }
            }
        }
        Command::Problems { json } => {
            let mut out = std::io::stdout().lock();
            cli::write_problems(&mut out, json).context("writing stdout")?;
        }
        Command::Sample {
            n,
            seed,
            problem: Some(name),
        } => {
            let problem = worker::problem::by_name(&name)?;
            let mut out = std::io::stdout().lock();
            cli::write_tasks(&mut out, problem, n, seed).context("writing stdout")?;
        }
        Command::Sample {
            n,
            seed,
            problem: None,
        } => {
            let states = worker::state_space::StateSpace::paper().sample(seed, n);
            println!("{}", serde_json::to_string(&states)?);
        }
    }
    Ok(())
}
