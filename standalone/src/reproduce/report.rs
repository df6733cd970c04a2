//! The report of a `reproduce` run: for every network it trained and every table of the
//! paper that has a value for it, the paper's figure, ours and their relative difference,
//! with the facts of the run that explain a gap (scale, convergence, split, scaling ranges,
//! epochs, learning rate, wall time, machine). Written as Markdown, JSON and CSV.

use super::paper::{self, PaperTable};
use crate::{Error, Result};
use fleet_types::dataset::{SplitSpec, TargetRange};
use fleet_types::training::TrainingTry;
use serde::{Deserialize, Serialize};
use std::fmt::Write;
use std::path::{Path, PathBuf};

/// What the machine was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    pub cores: usize,
    pub cpu: String,
    /// The trainer's backend: `flex` (CPU) or `wgpu` (GPU).
    pub backend: String,
    /// `none` on a CPU run.
    pub gpu: String,
}

/// One dataset of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetFacts {
    pub id: i64,
    /// The run's seed index, from 0 (`--seeds`).
    #[serde(default)]
    pub seed: u32,
    /// The dataset spec's own seed, which draws its initial states.
    #[serde(default)]
    pub dataset_seed: u64,
    pub objective: String,
    /// M.
    pub trajectories: i64,
    /// K.
    pub nodes: u32,
    pub converged: i64,
    pub failed: i64,
    pub converged_fraction: f64,
    /// From the first trajectory recorded to the last (from creation where none is recorded);
    /// `None` while it runs.
    pub generation_s: Option<f64>,
    /// Per control, the training pairs at the ends of its min–max scaling range; empty
    /// before a network has trained on the dataset.
    #[serde(default)]
    pub target_ranges: Vec<TargetRange>,
}

/// Trajectories and state→control pairs of one subset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SubsetSize {
    pub trajectories: usize,
    pub pairs: usize,
}

/// One trained (and evaluated) network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetworkFacts {
    pub objective: String,
    /// The run's seed index: the network trained on that seed's dataset with its own seed.
    #[serde(default)]
    pub seed: u32,
    #[serde(default)]
    pub dataset_id: i64,
    /// Every training try, the kept one marked: more than one where a try diverged.
    #[serde(default)]
    pub tries: Vec<TrainingTry>,
    /// What the training summary recorded of the dataset's target ranges (the dataset's
    /// facts carry them into the report).
    #[serde(skip)]
    pub target_ranges: Vec<TargetRange>,
    /// How the cell split its dataset, to read the ranges again where no summary has them.
    #[serde(skip)]
    pub split: SplitSpec,
    pub activation: String,
    pub units: usize,
    pub layers: usize,
    pub train: SubsetSize,
    pub validation: SubsetSize,
    pub test: SubsetSize,
    /// Physical width of the range the min–max scaling maps onto [−1, 1]: thrust in N,
    /// pitch rate in rad/s. The normalised MAE is the mean over both controls of
    /// 2 · MAE / range.
    pub target_range: [f64; 2],
    /// The plateau schedule's `min_delta` (absolute, on the scaled validation MSE): 0 halves
    /// the rate after 3 epochs without any improvement, Keras's 1e-4 after 3 without one
    /// larger than it.
    #[serde(default)]
    pub plateau_min_delta: f64,
    pub epochs: usize,
    pub best_epoch: usize,
    pub stop_reason: String,
    /// The range test's steepest descent and the rate it chose; `None` when the rate was set.
    pub steepest_lr: Option<f64>,
    pub initial_lr: f64,
    /// The range test's curve as a CSV file beside the report.
    pub lr_curve: Option<String>,
    pub training_s: Option<f64>,
    pub evaluation_s: Option<f64>,
    /// Algorithm 1's N: test trajectories flown.
    pub evaluated_trajectories: usize,
    /// Flights that never entered each ball of Table 1 within the horizon, by radius, and
    /// the horizon; they are left out of the mean stability time.
    pub never_entered: Vec<(f64, usize)>,
    pub stability_horizon_s: Option<f64>,
    /// What explains Table 1's figures; `None` without an equilibrium.
    #[serde(default)]
    pub equilibrium: Option<EquilibriumFacts>,
}

/// The figures behind Table 1 (module docs of `fleet_types::evaluation::equilibrium`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EquilibriumFacts {
    /// x_e's position (x, z), m.
    pub position: [f64; 2],
    /// m g, N: the thrust that holds the quadcopter at rest.
    pub hover_thrust: f64,
    /// clip(π(x_f)) (N, rad/s).
    pub control_at_target: Option<[f64; 2]>,
    /// Mean of the training trajectories' final controls (N, rad/s), which π(x_f) is fitted to.
    pub final_control_mean: Option<[f64; 2]>,
    /// Decay rate of the closed loop's slowest mode at x_e, 1/s.
    pub slowest_decay_rate: Option<f64>,
}

/// One figure: the paper's, ours and (ours − paper) / paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub table: String,
    pub objective: String,
    pub activation: String,
    pub units: usize,
    pub layers: usize,
    pub metric: String,
    pub paper: f64,
    /// The mean over the seeds that measured it.
    pub ours: Option<f64>,
    /// Sample standard deviation over the seeds; `None` for fewer than two.
    #[serde(default)]
    pub sd: Option<f64>,
    /// Each seed's value.
    #[serde(default)]
    pub per_seed: Vec<SeedValue>,
    pub relative_difference: Option<f64>,
}

/// One seed's value of a figure.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeedValue {
    pub seed: u32,
    pub value: f64,
}

/// The normalised MAE with the control bounds as the range: comparable between datasets,
/// whose own min–max ranges differ, and derivable from the paper's physical MAEs.
pub const MAE_BOUNDS: &str = "mae_normalised_bounds";

/// The mean over the controls of 2 · MAE / width, the paper's normalisation (targets scaled
/// onto [−1, 1]) with `widths` as each control's range.
pub fn normalised_by(mae: [f64; 2], widths: [f64; 2]) -> f64 {
    (0..2).map(|c| 2.0 * mae[c] / widths[c]).sum::<f64>() / 2.0
}

/// A network of the run with no figure in the tables: its training cell did not finish, or
/// its sweep never started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Untrained {
    pub objective: String,
    /// `100-3 softplus`.
    pub network: String,
    #[serde(default)]
    pub seed: u32,
    pub sweep_id: Option<i64>,
    /// The training job's state (queued, running, failed, cancelled), or `not started`.
    pub state: String,
    pub epochs: i64,
    pub last_error: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub command: String,
    pub machine: Machine,
    pub wall_s: f64,
    /// Dataset seeds of the run.
    #[serde(default = "one_seed")]
    pub seeds: u32,
    /// The control bounds' widths (N, rad/s) of [`MAE_BOUNDS`].
    #[serde(default)]
    pub control_bound_widths: [f64; 2],
    pub datasets: Vec<DatasetFacts>,
    pub networks: Vec<NetworkFacts>,
    #[serde(default)]
    pub untrained: Vec<Untrained>,
    pub comparisons: Vec<Comparison>,
}

fn one_seed() -> u32 {
    1
}

/// Our value of each published metric for one network, by metric name.
pub type Measured = Vec<(String, f64)>;

impl Report {
    /// Pairs every published value of the networks that ran with ours, averaged over the
    /// seeds of each network; Table 5 also gets the MAE normalised by the control bounds
    /// (`widths`), the paper's derived from its physical MAEs.
    pub fn compare(networks: &[(NetworkFacts, Measured)], widths: [f64; 2]) -> Vec<Comparison> {
        let mut out = Vec::new();
        for table in PaperTable::ALL {
            let mut seen: Vec<(&str, &str, usize, usize)> = Vec::new();
            for (n, _) in networks {
                let key = (
                    n.objective.as_str(),
                    n.activation.as_str(),
                    n.units,
                    n.layers,
                );
                if seen.contains(&key) {
                    continue;
                }
                seen.push(key);
                let seeds: Vec<(u32, &Measured)> = networks
                    .iter()
                    .filter(|(m, _)| {
                        (
                            m.objective.as_str(),
                            m.activation.as_str(),
                            m.units,
                            m.layers,
                        ) == key
                    })
                    .map(|(m, measured)| (m.seed, measured))
                    .collect();
                for (metric, value) in published(table, n, widths) {
                    out.push(Comparison::of(table, n, metric, value, &seeds));
                }
            }
        }
        out
    }

    /// `report.md`, `report.json` and one CSV per table of the paper, in `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut written = Vec::new();
        let mut put = |name: &str, text: String| -> Result<()> {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
            written.push(path);
            Ok(())
        };
        put("report.md", self.to_markdown())?;
        let json =
            serde_json::to_string_pretty(self).map_err(|e| Error::internal(e.to_string()))?;
        put("report.json", json + "\n")?;
        for table in PaperTable::ALL {
            let mut csv = String::from(
                "table,objective,activation,units,layers,metric,paper,ours,sd,relative_difference\r\n",
            );
            for c in self.comparisons.iter().filter(|c| c.table == table.name()) {
                let _ = write!(
                    csv,
                    "{},{},{},{},{},{},{},{},{},{}\r\n",
                    c.table,
                    c.objective,
                    c.activation,
                    c.units,
                    c.layers,
                    c.metric,
                    c.paper,
                    c.ours.map_or(String::new(), |v| v.to_string()),
                    c.sd.map_or(String::new(), |v| v.to_string()),
                    c.relative_difference
                        .map_or(String::new(), |v| v.to_string()),
                );
            }
            put(&format!("{}.csv", table.name()), csv)?;
        }
        Ok(written)
    }

    pub fn to_markdown(&self) -> String {
        let mut out = String::from("# Reproduction of Tailor & Izzo's tables\n\n");
        let m = &self.machine;
        let _ = writeln!(
            out,
            "`{}`\n\nMachine: {} cores ({}), trainer backend {}, GPU {}. Wall time {}.\n",
            self.command,
            m.cores,
            m.cpu,
            m.backend,
            m.gpu,
            duration(Some(self.wall_s))
        );
        if self.seeds > 1 {
            let _ = writeln!(
                out,
                "{} dataset seeds, each network trained on each with its own seed: every figure below is the mean ± sample standard deviation over them, each seed's value in report.json.\n",
                self.seeds
            );
        }
        out.push_str("## Datasets\n\n| objective | seed | M | K | converged | failed | converged fraction | generation |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for d in &self.datasets {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {} | {} | {:.4} | {} |",
                d.objective,
                d.dataset_seed,
                d.trajectories,
                d.nodes,
                d.converged,
                d.failed,
                d.converged_fraction,
                duration(d.generation_s)
            );
        }
        self.write_target_ranges(&mut out);
        out.push_str("\n## Networks\n\n| objective | network | seed | train / validation / test trajectories (pairs) | target ranges (N, rad/s) | steepest descent | initial rate | plateau min_delta | epochs (best) | stop | tries | training | evaluation (N) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for n in &self.networks {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} ({}) / {} ({}) / {} ({}) | {:.3}, {:.3} | {} | {:.0e} | {:e} | {} ({}) | {} | {} | {} | {} ({}) |",
                n.objective,
                net_name(n.units, n.layers, &n.activation),
                n.seed,
                n.train.trajectories,
                n.train.pairs,
                n.validation.trajectories,
                n.validation.pairs,
                n.test.trajectories,
                n.test.pairs,
                n.target_range[0],
                n.target_range[1],
                n.steepest_lr
                    .map_or("set by hand".into(), |lr| format!("{lr:.2e}")),
                n.initial_lr,
                n.plateau_min_delta,
                n.epochs,
                n.best_epoch,
                n.stop_reason,
                tries(&n.tries),
                duration(n.training_s),
                duration(n.evaluation_s),
                n.evaluated_trajectories
            );
        }
        if !self.untrained.is_empty() {
            out.push_str("\nNot in the tables:\n\n| objective | network | sweep | state | epochs | last error |\n| --- | --- | --- | --- | --- | --- |\n");
            for u in &self.untrained {
                let _ = writeln!(
                    out,
                    "| {} | {} | {} | {} | {} | {} |",
                    u.objective,
                    u.network,
                    u.sweep_id.map_or("–".into(), |id| id.to_string()),
                    u.state,
                    u.epochs,
                    u.last_error
                        .as_deref()
                        .map_or("–".into(), |e| e.replace('|', "/").replace('\n', " ")),
                );
            }
        }
        let curves: Vec<&NetworkFacts> = self
            .networks
            .iter()
            .filter(|n| n.lr_curve.is_some())
            .collect();
        if !curves.is_empty() {
            out.push_str("\nRange-test curves (learning rate, minibatch loss, smoothed loss):");
            for n in curves {
                let file = n.lr_curve.as_deref().unwrap_or_default();
                let _ = write!(
                    out,
                    " [{} {}]({file}),",
                    n.objective,
                    net_name(n.units, n.layers, &n.activation)
                );
            }
            out.pop();
            out.push_str(".\n");
        }
        let never: Vec<String> = self
            .networks
            .iter()
            .filter(|n| n.never_entered.iter().any(|(_, k)| *k > 0))
            .map(|n| {
                format!(
                    "{} {}: {}",
                    n.objective,
                    net_name(n.units, n.layers, &n.activation),
                    n.never_entered
                        .iter()
                        .map(|(r, k)| format!("{k} at r = {r:e}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
            .collect();
        let explained: Vec<(&NetworkFacts, &EquilibriumFacts)> = self
            .networks
            .iter()
            .filter_map(|n| n.equilibrium.as_ref().map(|e| (n, e)))
            .collect();
        if !explained.is_empty() {
            out.push_str("\n## Behind Table 1: the equilibrium and the slowest mode\n\nThe paper ties x_e's distance from the target to the control the policy gives at the target, which the data fit to the mean of the trajectories' final controls; the hover control is [m g, 0]. Once the closed loop's slowest mode at x_e dominates, each tenfold smaller ball costs ln 10 / rate more seconds: compare it with the measured spacing of the two smallest radii.\n\n| objective | network | x_e (x, z) (m) | π(x_f) − [m g, 0] (N, rad/s) | training final controls' mean − [m g, 0] | slowest mode (1/s) | ln 10 / rate (s) | t(1e-5) − t(1e-4): ours, paper (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n");
            for (n, e) in explained {
                let offset = |u: Option<[f64; 2]>| {
                    u.map_or("–".into(), |u| {
                        format!("{:+.4}, {:+.4}", u[0] - e.hover_thrust, u[1])
                    })
                };
                let [ours, published] = self.smallest_radii_spacing(n);
                let _ = writeln!(
                    out,
                    "| {} | {} | {:+.4}, {:+.4} | {} | {} | {} | {} | {}, {} |",
                    n.objective,
                    net_name(n.units, n.layers, &n.activation),
                    e.position[0],
                    e.position[1],
                    offset(e.control_at_target),
                    offset(e.final_control_mean),
                    e.slowest_decay_rate
                        .map_or("–".into(), |r| format!("{r:.3}")),
                    e.slowest_decay_rate
                        .filter(|r| *r > 0.0)
                        .map_or("–".into(), |r| format!(
                            "{:.2}",
                            std::f64::consts::LN_10 / r
                        )),
                    ours.map_or("–".into(), |s| format!("{s:.2}")),
                    published.map_or("–".into(), |s| format!("{s:.2}")),
                );
            }
        }
        out.push_str("\nStability time is the mean entry time of the flights that entered the ball within the horizon");
        if never.is_empty() {
            out.push_str("; every flight entered every ball.\n");
        } else {
            let _ = writeln!(out, "; flights that never entered: {}.", never.join("; "));
        }
        for table in PaperTable::ALL {
            let rows: Vec<&Comparison> = self
                .comparisons
                .iter()
                .filter(|c| c.table == table.name())
                .collect();
            if rows.is_empty() {
                continue;
            }
            let _ = writeln!(out, "\n## {}\n", table.title());
            out.push_str("| objective | network | figure | paper | ours | difference |\n| --- | --- | --- | --- | --- | --- |\n");
            for c in rows {
                let ours = match (c.ours, c.sd) {
                    (Some(mean), Some(sd)) => {
                        format!("{} ± {}", significant(mean), significant(sd))
                    }
                    (mean, _) => mean.map_or("–".into(), significant),
                };
                let _ = writeln!(
                    out,
                    "| {} | {} | {} | {} | {} | {} |",
                    c.objective,
                    net_name(c.units, c.layers, &c.activation),
                    metric_label(&c.metric),
                    significant(c.paper),
                    ours,
                    c.relative_difference
                        .map_or("–".into(), |d| format!("{:+.1} %", 100.0 * d)),
                );
            }
        }
        out
    }
}

/// The paper's values for one network in one table, with the bounds-normalised MAE
/// derived where Table 5 has both physical MAEs.
fn published(table: PaperTable, n: &NetworkFacts, widths: [f64; 2]) -> Vec<(String, f64)> {
    let rows: Vec<&paper::Published> =
        paper::of(table, &n.objective, &n.activation, n.units, n.layers).collect();
    let value = |metric: &str| rows.iter().find(|p| p.metric == metric).map(|p| p.value);
    let mut out: Vec<(String, f64)> = rows.iter().map(|p| (p.metric.clone(), p.value)).collect();
    if table == PaperTable::Table5
        && let (Some(u1), Some(u2)) = (value("mae_u1"), value("mae_u2"))
    {
        out.insert(1, (MAE_BOUNDS.into(), normalised_by([u1, u2], widths)));
    }
    out
}

impl Comparison {
    fn of(
        table: PaperTable,
        n: &NetworkFacts,
        metric: String,
        paper: f64,
        seeds: &[(u32, &Measured)],
    ) -> Self {
        let per_seed: Vec<SeedValue> = seeds
            .iter()
            .filter_map(|(seed, measured)| {
                measured
                    .iter()
                    .find(|(m, _)| *m == metric)
                    .map(|(_, v)| *v)
                    .filter(|v| v.is_finite())
                    .map(|value| SeedValue { seed: *seed, value })
            })
            .collect();
        let k = per_seed.len() as f64;
        let ours = (k > 0.0).then(|| per_seed.iter().map(|s| s.value).sum::<f64>() / k);
        let sd = ours.filter(|_| k >= 2.0).map(|mean| {
            (per_seed
                .iter()
                .map(|s| (s.value - mean).powi(2))
                .sum::<f64>()
                / (k - 1.0))
                .sqrt()
        });
        Comparison {
            table: table.name().into(),
            objective: n.objective.clone(),
            activation: n.activation.clone(),
            units: n.units,
            layers: n.layers,
            metric,
            paper,
            ours,
            sd,
            per_seed,
            relative_difference: ours.map(|o| (o - paper) / paper),
        }
    }
}

impl Report {
    /// Each dataset's min–max range per control and the training pairs at its ends: the
    /// range sets what a normalised MAE means, and it follows a few extreme samples.
    fn write_target_ranges(&self, out: &mut String) {
        let with: Vec<&DatasetFacts> = self
            .datasets
            .iter()
            .filter(|d| !d.target_ranges.is_empty())
            .collect();
        if with.is_empty() {
            return;
        }
        let _ = writeln!(
            out,
            "\n## Target ranges and where their extremes come from\n\nThe min–max scaling of each control maps the training pairs' range onto [−1, 1], so the normalised MAE of Table 5 is in units of that range; the control bounds' widths ({} N, {} rad/s) give the normalised MAE that is comparable between datasets. Each end of a range is one pair: its trajectory, grid point and state ({}).\n\n| objective | seed | control | range | min (trajectory, point: state) | max (trajectory, point: state) |\n| --- | --- | --- | --- | --- | --- |",
            significant(self.control_bound_widths[0]),
            significant(self.control_bound_widths[1]),
            worker::state_space::STATE_NAMES.join(", ")
        );
        let end = |e: &fleet_types::dataset::TargetExtreme| {
            format!(
                "{} ({}, {}: {})",
                significant(e.value),
                e.trajectory_id,
                e.point,
                e.state
                    .iter()
                    .map(|v| format!("{v:.3}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        for d in with {
            for (name, r) in ["thrust (N)", "pitch rate (rad/s)"]
                .iter()
                .zip(&d.target_ranges)
            {
                let _ = writeln!(
                    out,
                    "| {} | {} | {name} | {} | {} | {} |",
                    d.objective,
                    d.dataset_seed,
                    significant(r.max.value - r.min.value),
                    end(&r.min),
                    end(&r.max)
                );
            }
        }
    }

    /// t(1e-5) − t(1e-4) of a network's Table 1 rows, ours and the paper's (s): the seconds
    /// the slowest mode costs a tenfold smaller ball.
    fn smallest_radii_spacing(&self, n: &NetworkFacts) -> [Option<f64>; 2] {
        let row = |metric: &str| {
            self.comparisons.iter().find(|c| {
                c.objective == n.objective
                    && c.activation == n.activation
                    && c.units == n.units
                    && c.layers == n.layers
                    && c.metric == metric
            })
        };
        let (Some(small), Some(large)) =
            (row("stability_time_s_r1e-5"), row("stability_time_s_r1e-4"))
        else {
            return [None, None];
        };
        [
            small.ours.zip(large.ours).map(|(a, b)| a - b),
            Some(small.paper - large.paper),
        ]
    }
}

pub fn net_name(units: usize, layers: usize, activation: &str) -> String {
    format!("{units}-{layers} {activation}")
}

/// `1`, or each try's initial rate and stop: `1e-1 diverged, 1e-2 early_stopping (kept)`.
fn tries(tries: &[TrainingTry]) -> String {
    if tries.len() <= 1 {
        return "1".into();
    }
    tries
        .iter()
        .map(|t| {
            let stop = serde_json::to_value(t.stop_reason)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default();
            format!(
                "{:.0e} {stop}{}",
                t.learning_rate,
                if t.kept { " (kept)" } else { "" }
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn metric_label(metric: &str) -> String {
    match metric {
        "mae_normalised" => "MAE normalised".into(),
        MAE_BOUNDS => "MAE normalised by the control bounds".into(),
        "mae_u1" => "MAE u1 (N)".into(),
        "mae_u2" => "MAE u2 (rad/s)".into(),
        "optimality_pct" => "optimality (%)".into(),
        "equilibrium_distance_m" => "equilibrium distance (m)".into(),
        other => match other.strip_prefix("stability_time_s_r") {
            Some(r) => format!("stability time (s), r = {r}"),
            None => other.into(),
        },
    }
}

fn significant(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return x.to_string();
    }
    if x.abs() < 1e-3 || x.abs() >= 1e5 {
        format!("{x:.3e}")
    } else {
        let decimals = (3.0 - x.abs().log10().floor()).max(0.0) as usize;
        format!("{x:.decimals$}")
    }
}

fn duration(seconds: Option<f64>) -> String {
    match seconds {
        None => "–".into(),
        Some(s) if s < 120.0 => format!("{s:.0} s"),
        Some(s) if s < 7200.0 => format!("{:.1} min", s / 60.0),
        Some(s) => format!("{:.2} h", s / 3600.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn network(units: usize, layers: usize, activation: &str) -> NetworkFacts {
        let size = |trajectories| SubsetSize {
            trajectories,
            pairs: trajectories * 59,
        };
        NetworkFacts {
            objective: "qoc".into(),
            seed: 0,
            dataset_id: 1,
            tries: Vec::new(),
            target_ranges: Vec::new(),
            split: SplitSpec::default(),
            activation: activation.into(),
            units,
            layers,
            train: size(160),
            validation: size(20),
            test: size(20),
            target_range: [9.1, 66.0],
            plateau_min_delta: 1e-4,
            epochs: 40,
            best_epoch: 35,
            stop_reason: "early_stopping".into(),
            steepest_lr: Some(2.5e-4),
            initial_lr: 1e-3,
            lr_curve: Some("lr-qoc-100x3-relu.csv".into()),
            training_s: Some(75.0),
            evaluation_s: Some(12.5),
            evaluated_trajectories: 100,
            never_entered: vec![(1e-1, 0), (1e-5, 3)],
            stability_horizon_s: Some(30.0),
            equilibrium: (activation == "relu").then_some(EquilibriumFacts {
                position: [-0.0012, 0.003],
                hover_thrust: 3.8,
                control_at_target: Some([3.81, 0.002]),
                final_control_mean: Some([3.8125, 0.001]),
                slowest_decay_rate: Some(2.9),
            }),
        }
    }

    /// The paper's bounds: F ∈ [0, 9.1] N, ω ∈ [−35, 35] rad/s.
    const WIDTHS: [f64; 2] = [9.1, 70.0];

    fn report() -> Report {
        let measured: Measured = vec![
            ("mae_normalised".into(), 0.0071),
            ("mae_u1".into(), 0.0496),
            ("optimality_pct".into(), 0.08),
            ("stability_time_s_r1e-1".into(), 2.449),
            ("stability_time_s_r1e-4".into(), 3.9),
            ("stability_time_s_r1e-5".into(), 4.7),
        ];
        let networks = vec![
            (network(100, 3, "relu"), measured.clone()),
            (
                network(100, 3, "softplus"),
                vec![("mae_normalised".into(), f64::NAN)],
            ),
        ];
        Report {
            command: "standalone reproduce".into(),
            machine: Machine {
                cores: 2,
                cpu: "test CPU".into(),
                backend: "flex".into(),
                gpu: "none".into(),
            },
            wall_s: 3600.0,
            seeds: 1,
            control_bound_widths: WIDTHS,
            datasets: vec![DatasetFacts {
                id: 1,
                seed: 0,
                dataset_seed: 1,
                objective: "qoc".into(),
                trajectories: 200,
                nodes: 30,
                converged: 200,
                failed: 0,
                converged_fraction: 1.0,
                generation_s: Some(10.0),
                target_ranges: Vec::new(),
            }],
            comparisons: Report::compare(&networks, WIDTHS),
            networks: networks.into_iter().map(|(n, _)| n).collect(),
            untrained: vec![Untrained {
                objective: "toc".into(),
                network: "100-3 softplus".into(),
                seed: 0,
                sweep_id: Some(5),
                state: "cancelled".into(),
                epochs: 6,
                last_error: None,
            }],
        }
    }

    #[test]
    fn every_published_figure_of_a_network_is_compared_and_the_json_round_trips() {
        let r = report();
        let of = |table: &str, activation: &str| {
            r.comparisons
                .iter()
                .filter(|c| c.table == table && c.activation == activation)
                .collect::<Vec<_>>()
        };
        // 100-3 ReLU: Table 5 (3, and the MAE normalised by the bounds), softplus table (1),
        // optimality (2), Table 1 (6).
        assert_eq!(of("table5", "relu").len(), 4);
        assert_eq!(of("softplus", "relu").len(), 1);
        assert_eq!(of("optimality", "relu").len(), 2);
        assert_eq!(of("table1", "relu").len(), 6);
        // Softplus nets stand only in the softplus table.
        assert_eq!(of("table5", "softplus").len(), 0);
        assert_eq!(of("softplus", "softplus").len(), 1);
        let mae = &of("table5", "relu")[0];
        assert_eq!(
            (mae.metric.as_str(), mae.paper, mae.ours),
            ("mae_normalised", 0.0070, Some(0.0071))
        );
        assert!((mae.relative_difference.unwrap() - (0.0071 - 0.0070) / 0.0070).abs() < 1e-12);
        // What was not measured, or not finite, has no figure and no difference.
        let u2 = of("table5", "relu")
            .into_iter()
            .find(|c| c.metric == "mae_u2")
            .unwrap();
        assert_eq!((u2.ours, u2.relative_difference), (None, None));
        // The paper's bounds-normalised MAE from its physical MAEs (0.0516 N, 0.0909 rad/s).
        let bounds = of("table5", "relu")
            .into_iter()
            .find(|c| c.metric == MAE_BOUNDS)
            .unwrap();
        assert!((bounds.paper - (0.0516 / 9.1 + 0.0909 / 70.0)).abs() < 1e-12);
        // One seed: a mean without a spread.
        assert_eq!((mae.sd, mae.per_seed.len()), (None, 1));
        assert_eq!(of("softplus", "softplus")[0].ours, None);

        let json = serde_json::to_string(&r).unwrap();
        let back: Report = serde_json::from_str(&json).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn seeds_of_one_network_become_a_mean_and_a_sample_deviation() {
        let seed = |s: u32, mae: f64| {
            let mut n = network(100, 3, "relu");
            n.seed = s;
            (n, vec![("mae_normalised".to_owned(), mae)])
        };
        let networks = vec![seed(0, 0.0070), seed(1, 0.0090), seed(2, 0.0110)];
        let rows = Report::compare(&networks, WIDTHS);
        let mae = rows
            .iter()
            .find(|c| c.table == "table5" && c.metric == "mae_normalised")
            .unwrap();
        assert!((mae.ours.unwrap() - 0.0090).abs() < 1e-12);
        assert!((mae.sd.unwrap() - 0.0020).abs() < 1e-12, "{:?}", mae.sd);
        assert_eq!(
            mae.per_seed.iter().map(|s| s.seed).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        // One row per network and figure, not per seed.
        assert_eq!(
            rows.iter()
                .filter(|c| c.table == "table5" && c.metric == "mae_normalised")
                .count(),
            1
        );
        let mut r = report();
        r.comparisons = rows;
        assert!(
            r.to_markdown().contains(
                "| qoc | 100-3 relu | MAE normalised | 0.007000 | 0.009000 ± 0.002000 | +28.6 % |"
            ),
            "{}",
            r.to_markdown()
        );
    }

    #[test]
    fn the_markdown_has_a_row_per_comparison_and_the_csvs_a_line_each() {
        let r = report();
        let md = r.to_markdown();
        for table in PaperTable::ALL {
            assert!(
                md.contains(&format!("## {}", table.title())),
                "{}",
                table.title()
            );
        }
        assert!(
            md.contains("| qoc | 100-3 relu | MAE normalised | 0.007000 | 0.007100 | +1.4 % |"),
            "{md}"
        );
        assert!(md.contains("3 at r = 1e-5"), "{md}");
        assert!(
            md.contains("| toc | 100-3 softplus | 5 | cancelled | 6 | – |"),
            "{md}"
        );
        // The equilibrium's explanation: offsets from hover, ln 10 / 2.9 = 0.79 s against the
        // measured spacing 4.7 − 3.9 and the paper's 4.421 − 3.634.
        assert!(
            md.contains("| qoc | 100-3 relu | -0.0012, +0.0030 | +0.0100, +0.0020 | +0.0125, +0.0010 | 2.900 | 0.79 | 0.80, 0.79 |"),
            "{md}"
        );
        let dir = tempfile::tempdir().unwrap();
        let files = r.write(dir.path()).unwrap();
        assert_eq!(files.len(), 2 + PaperTable::ALL.len());
        let csv = std::fs::read_to_string(dir.path().join("table1.csv")).unwrap();
        assert_eq!(csv.lines().count(), 1 + 6);
    }
}
