//! The paper's tables from a sweep's trained and evaluated cells: test MAE (Table 5 and its
//! softplus twin), optimality, equilibrium and stability time (Table 1), and the control
//! profiles of Fig. 7 with smoothness figures. One [`Table`] shape renders as JSON, CSV or
//! Markdown.

use crate::store::Db;
use crate::sweep::objective_of;
use crate::{Error, Result};
use fleet_types::evaluation::{EquilibriumOutcome, Evaluation};
use fleet_types::metrics::TestMetrics;
use serde::Serialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Mae,
    Optimality,
    Stability,
    Profiles,
}

impl std::str::FromStr for Kind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "mae" => Ok(Self::Mae),
            "optimality" => Ok(Self::Optimality),
            "stability" => Ok(Self::Stability),
            "profiles" => Ok(Self::Profiles),
            other => Err(Error::NotFound(format!(
                "table {other:?} (one of mae, optimality, stability, profiles)"
            ))),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Json,
    Csv,
    Markdown,
}

impl std::str::FromStr for Format {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "json" => Ok(Self::Json),
            "csv" => Ok(Self::Csv),
            "markdown" | "md" => Ok(Self::Markdown),
            other => Err(Error::invalid(
                "format",
                format!("{other:?} is not one of json, csv, markdown"),
            )),
        }
    }
}

/// Rows of JSON scalars (numbers, strings, booleans or null) under named columns.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Table {
    pub title: String,
    pub columns: Vec<String>,
    pub rows: Vec<Vec<Value>>,
    /// Cells `(row, column)` that are the best of their width, shown bold in Markdown.
    #[serde(skip)]
    pub best: Vec<(usize, usize)>,
    /// What the columns mean and their units.
    pub notes: Vec<String>,
}

impl Table {
    /// RFC 4180; numbers in Rust's shortest round-trip form, so the CSV parses back to
    /// exactly the JSON values.
    pub fn to_csv(&self) -> String {
        let mut out = String::new();
        let line = |cells: Vec<String>| cells.join(",") + "\r\n";
        out.push_str(&line(self.columns.iter().map(|c| csv_field(c)).collect()));
        for row in &self.rows {
            out.push_str(&line(
                row.iter()
                    .map(|v| match v {
                        Value::Null => String::new(),
                        Value::String(s) => csv_field(s),
                        other => other.to_string(),
                    })
                    .collect(),
            ));
        }
        out
    }

    pub fn to_markdown(&self) -> String {
        let mut out = format!("### {}\n\n", self.title);
        let _ = writeln!(out, "| {} |", self.columns.join(" | "));
        let _ = writeln!(
            out,
            "|{}|",
            self.columns
                .iter()
                .map(|_| " --- ")
                .collect::<Vec<_>>()
                .join("|")
        );
        for (r, row) in self.rows.iter().enumerate() {
            let cells: Vec<String> = row
                .iter()
                .enumerate()
                .map(|(c, v)| {
                    let text = match v {
                        Value::Null => "–".to_owned(),
                        Value::Number(n) => n.as_f64().map_or_else(|| n.to_string(), significant),
                        Value::String(s) => s.replace('|', "\\|"),
                        other => other.to_string(),
                    };
                    if self.best.contains(&(r, c)) {
                        format!("**{text}**")
                    } else {
                        text
                    }
                })
                .collect();
            let _ = writeln!(out, "| {} |", cells.join(" | "));
        }
        for note in &self.notes {
            let _ = writeln!(out, "\n{note}");
        }
        out
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// Four significant digits, integers as they are.
fn significant(x: f64) -> String {
    if x == x.trunc() && x.abs() < 1e9 {
        return format!("{x}");
    }
    let magnitude = x.abs().log10().floor();
    if x != 0.0 && !(-3.0..5.0).contains(&magnitude) {
        format!("{x:.3e}")
    } else {
        let decimals = (3.0 - magnitude).max(0.0) as usize;
        format!("{x:.decimals$}")
    }
}

/// A trained (and perhaps evaluated) cell, as the tables read it.
struct Cell {
    idx: i64,
    /// Column label of the cell's dataset: its objective, or objective and id when the sweep
    /// has two datasets of one objective.
    dataset: String,
    units: i64,
    layers: i64,
    activation: String,
    test: Option<TestMetrics>,
    evaluation: Option<Evaluation>,
}

#[derive(sqlx::FromRow)]
struct CellRow {
    idx: i64,
    dataset_id: i64,
    spec: String,
    units: i64,
    layers: i64,
    activation: String,
    report: Option<String>,
    evaluation: Option<String>,
}

async fn load(db: &Db, sweep_id: i64) -> Result<(Vec<String>, Vec<Cell>)> {
    crate::sweep::view(db, sweep_id).await?;
    let rows: Vec<CellRow> =
        sqlx::query_as(
            "SELECT c.idx, c.dataset_id, d.spec, c.units, c.layers, c.activation, c.report, c.evaluation \
             FROM cells c JOIN datasets d ON d.id = c.dataset_id WHERE c.sweep_id = ? ORDER BY c.idx",
        )
        .bind(sweep_id)
        .fetch_all(&db.read)
        .await?;
    let mut objectives: BTreeMap<i64, String> = BTreeMap::new();
    for row in &rows {
        objectives.insert(row.dataset_id, objective_of(&row.spec));
    }
    let label = |dataset_id: i64| {
        let objective = &objectives[&dataset_id];
        if objectives.values().filter(|o| *o == objective).count() > 1 {
            format!("{objective}-d{dataset_id}")
        } else {
            objective.clone()
        }
    };
    let mut labels: Vec<String> = objectives.keys().map(|&id| label(id)).collect();
    labels.dedup();
    let cells = rows
        .into_iter()
        .map(
            |CellRow {
                 idx,
                 dataset_id,
                 units,
                 layers,
                 activation,
                 report,
                 evaluation,
                 ..
             }| Cell {
                idx,
                dataset: label(dataset_id),
                units,
                layers,
                activation,
                test: report
                    .as_deref()
                    .and_then(|r| serde_json::from_str::<Value>(r).ok())
                    .and_then(|r| serde_json::from_value(r["test"].clone()).ok()),
                evaluation: evaluation.as_deref().and_then(|e| {
                    serde_json::from_str(e)
                        .map_err(|error| {
                            tracing::warn!(
                                sweep_id,
                                cell = idx,
                                %error,
                                "stored evaluation does not read; left out of the tables"
                            )
                        })
                        .ok()
                }),
            },
        )
        .collect();
    Ok((labels, cells))
}

/// One row per network of the grid (activation, units, layers), in the paper's order.
fn networks(cells: &[Cell]) -> Vec<(String, i64, i64)> {
    let mut nets: Vec<(String, i64, i64)> = cells
        .iter()
        .map(|c| (c.activation.clone(), c.units, c.layers))
        .collect();
    nets.sort();
    nets.dedup();
    nets
}

fn find<'a>(cells: &'a [Cell], net: &(String, i64, i64), dataset: &str) -> Option<&'a Cell> {
    cells.iter().find(|c| {
        c.dataset == dataset && c.activation == net.0 && c.units == net.1 && c.layers == net.2
    })
}

fn number(x: Option<f64>) -> Value {
    x.filter(|v| v.is_finite())
        .map_or(Value::Null, |v| json!(v))
}

pub async fn build(db: &Db, sweep_id: i64, kind: Kind) -> Result<Table> {
    let (labels, cells) = load(db, sweep_id).await?;
    Ok(match kind {
        Kind::Mae => mae(&labels, &cells),
        Kind::Optimality => optimality(&labels, &cells),
        Kind::Stability => stability(&cells),
        Kind::Profiles => profiles(&cells),
    })
}

fn mae(labels: &[String], cells: &[Cell]) -> Table {
    // One column per control, u1..u_nu, of the problem with the most controls in the sweep
    // (the quadcopter's two: thrust and pitch rate).
    let controls = cells
        .iter()
        .filter_map(|c| c.test.as_ref().map(|t| t.mae_physical.len()))
        .max()
        .unwrap_or(2);
    let mut columns: Vec<String> = ["activation", "units", "layers"].map(String::from).to_vec();
    for l in labels {
        columns.push(format!("{l}_normalised"));
        columns.extend((1..=controls).map(|u| format!("{l}_u{u}")));
    }
    let nets = networks(cells);
    let rows: Vec<Vec<Value>> = nets
        .iter()
        .map(|net| {
            let mut row = vec![json!(net.0), json!(net.1), json!(net.2)];
            for l in labels {
                let t = find(cells, net, l).and_then(|c| c.test.as_ref());
                row.push(number(t.map(|t| t.mae_normalised)));
                row.extend(
                    (0..controls).map(|u| number(t.and_then(|t| t.mae_physical.get(u).copied()))),
                );
            }
            row
        })
        .collect();
    let best = best_per_width(&nets, &rows, 3..columns.len());
    Table {
        title: "Test MAE".into(),
        columns,
        rows,
        best,
        notes: vec![
            "normalised: mean absolute error of the controls after preprocessing; u1, u2, ...: the \
             problem's controls in its order and units (the quadcopter's u1: thrust, N; u2: pitch \
             rate, rad/s, the paper's Table 5). Bold: best of its width (units) and activation."
                .into(),
        ],
    }
}

/// The lowest value of each column among the networks of one width and activation.
fn best_per_width(
    nets: &[(String, i64, i64)],
    rows: &[Vec<Value>],
    columns: std::ops::Range<usize>,
) -> Vec<(usize, usize)> {
    let mut best = Vec::new();
    for c in columns {
        let mut groups: BTreeMap<(&str, i64), (usize, f64)> = BTreeMap::new();
        for (r, net) in nets.iter().enumerate() {
            let Some(v) = rows[r][c].as_f64() else {
                continue;
            };
            let entry = groups.entry((net.0.as_str(), net.1)).or_insert((r, v));
            if v < entry.1 {
                *entry = (r, v);
            }
        }
        best.extend(groups.values().map(|&(r, _)| (r, c)));
    }
    best.sort_unstable();
    best
}

/// Whether the family `label` has GCImOpt's success test: its evaluations are of a problem
/// whose goals are sampled (an empty fixed target), which has a success rate to report. The
/// quadcopter's tables keep the paper's columns.
fn has_success(cells: &[Cell], label: &str) -> bool {
    cells
        .iter()
        .filter(|c| c.dataset == label)
        .filter_map(|c| c.evaluation.as_ref())
        .any(|e| e.success.is_some() && e.target.is_empty())
}

fn optimality(labels: &[String], cells: &[Cell]) -> Table {
    let mut columns: Vec<String> = ["activation", "units", "layers"].map(String::from).to_vec();
    let mut starts = Vec::with_capacity(labels.len());
    for l in labels {
        starts.push(columns.len());
        columns.extend([
            format!("{l}_mae"),
            format!("{l}_optimality_pct"),
            format!("{l}_optimality_median_pct"),
            format!("{l}_optimality_std_pct"),
            format!("{l}_evaluated"),
            format!("{l}_failed"),
        ]);
        if has_success(cells, l) {
            columns.push(format!("{l}_success_pct"));
        }
    }
    let nets = networks(cells);
    let rows: Vec<Vec<Value>> = nets
        .iter()
        .map(|net| {
            let mut row = vec![json!(net.0), json!(net.1), json!(net.2)];
            for l in labels {
                let cell = find(cells, net, l);
                let o = cell
                    .and_then(|c| c.evaluation.as_ref())
                    .map(|e| &e.optimality);
                let spread = o.and_then(|o| o.relative_error.as_ref());
                row.extend([
                    number(cell.and_then(|c| c.test.as_ref()).map(|t| t.mae_normalised)),
                    number(spread.map(|s| 100.0 * s.mean)),
                    number(spread.map(|s| 100.0 * s.median)),
                    number(spread.map(|s| 100.0 * s.std)),
                    o.map_or(Value::Null, |_| json!(spread.map_or(0, |s| s.count))),
                    o.map_or(Value::Null, |o| json!(o.failures.len())),
                ]);
                if has_success(cells, l) {
                    let success = cell
                        .and_then(|c| c.evaluation.as_ref())
                        .and_then(|e| e.success.as_ref());
                    row.push(number(success.map(|s| 100.0 * s.rate)));
                }
            }
            row
        })
        .collect();
    let best_columns: Vec<usize> = starts.iter().flat_map(|&s| [s, s + 1]).collect();
    let mut best = Vec::new();
    for c in best_columns {
        best.extend(best_per_width(&nets, &rows, c..c + 1));
    }
    best.sort_unstable();
    Table {
        title: "Optimality".into(),
        columns,
        rows,
        best,
        notes: vec![
            "optimality: (j^π − j*)/j* in %, the paper's Algorithm 1 over the evaluated test \
             trajectories (mean, median, standard deviation); failed: flights or re-solves that \
             failed, counted and not averaged; success_pct (problems whose goals are sampled): \
             GCImOpt's success rate, flights that arrive at their goal within the objective's \
             longest final time, not before the problem's t_min."
                .into(),
        ],
    }
}

fn radius_label(r: f64) -> String {
    format!("{r:e}")
}

fn stability(cells: &[Cell]) -> Table {
    let radii: Vec<f64> = cells
        .iter()
        .filter_map(|c| c.evaluation.as_ref()?.stability.as_ref())
        .flat_map(|s| s.radii.iter().map(|r| r.radius))
        .fold(Vec::new(), |mut acc, r| {
            if !acc.contains(&r) {
                acc.push(r);
            }
            acc
        });
    let mut columns: Vec<String> = ["dataset", "activation", "units", "layers", "distance_m"]
        .map(String::from)
        .to_vec();
    for &r in &radii {
        columns.push(format!("t_{}_s", radius_label(r)));
    }
    for &r in &radii {
        columns.push(format!("never_{}", radius_label(r)));
    }
    let mut sorted: Vec<&Cell> = cells.iter().filter(|c| c.evaluation.is_some()).collect();
    sorted.sort_by(|a, b| {
        (&a.dataset, &a.activation, a.units, a.layers).cmp(&(
            &b.dataset,
            &b.activation,
            b.units,
            b.layers,
        ))
    });
    let rows = sorted
        .iter()
        .map(|c| {
            let e = c.evaluation.as_ref().expect("filtered");
            let mut row = vec![
                json!(c.dataset),
                json!(c.activation),
                json!(c.units),
                json!(c.layers),
            ];
            row.push(match &e.equilibrium {
                EquilibriumOutcome::Found(eq) => number(Some(eq.distance_from_target)),
                EquilibriumOutcome::NotFound(_) => Value::Null,
            });
            let at = |r: f64| {
                e.stability
                    .as_ref()
                    .and_then(|s| s.radii.iter().find(|x| x.radius == r))
            };
            for &r in &radii {
                row.push(number(at(r).and_then(|x| x.time.as_ref()).map(|t| t.mean)));
            }
            for &r in &radii {
                row.push(at(r).map_or(Value::Null, |x| json!(x.never_entered)));
            }
            row
        })
        .collect();
    let horizon = cells
        .iter()
        .find_map(|c| c.evaluation.as_ref()?.stability.as_ref().map(|s| s.horizon));
    Table {
        title: "Equilibrium and stability time".into(),
        columns,
        rows,
        best: Vec::new(),
        notes: vec![format!(
            "distance_m: ‖x_e − target‖ of the closed loop's equilibrium x_e (null: none found); \
             t_r_s: mean time, s, at which the flight first enters the Chebyshev ball of radius r \
             around x_e (the paper's Table 1); never_r: flights that did not within the horizon of {} s.",
            horizon.map_or("–".to_owned(), |h| h.to_string())
        )],
    }
}

/// Fig. 7's series in long form (one row per cell, variable and offset), then the
/// smoothness figures of the flown controls as rows whose `variable` is `smoothness`.
fn profiles(cells: &[Cell]) -> Table {
    let columns: Vec<String> = [
        "cell",
        "dataset",
        "activation",
        "units",
        "layers",
        "variable",
        "value",
        "thrust",
        "pitch_rate",
    ]
    .map(String::from)
    .to_vec();
    let mut rows = Vec::new();
    for c in cells {
        let Some(e) = &c.evaluation else { continue };
        let head = || {
            vec![
                json!(c.idx),
                json!(c.dataset),
                json!(c.activation),
                json!(c.units),
                json!(c.layers),
            ]
        };
        // Fig. 7 is the quadcopter's, about its fixed target; other problems have none.
        let Some(p) = &e.profiles else { continue };
        // Thrust as z varies, then pitch rate as x varies: one control per variable.
        for (variable, state, thrust, pitch_rate) in [
            ("z", 2, Some(&p.thrust_vs_z), None),
            ("x", 0, None, Some(&p.pitch_rate_vs_x)),
        ] {
            let at = |series: Option<&Vec<f64>>, i: usize| {
                series.map_or(Value::Null, |s| number(s.get(i).copied()))
            };
            for (i, offset) in p.offset.iter().enumerate() {
                let mut row = head();
                row.extend([
                    json!(variable),
                    json!(e.target[state] + offset),
                    at(thrust, i),
                    at(pitch_rate, i),
                ]);
                rows.push(row);
            }
        }
        if let Some(s) = &e.smoothness {
            for (name, figure) in [
                ("total_variation_per_second", &s.total_variation_per_second),
                (
                    "mean_squared_second_difference",
                    &s.mean_squared_second_difference,
                ),
            ] {
                let mut row = head();
                row.extend([
                    json!("smoothness"),
                    json!(name),
                    number(figure.first().copied()),
                    number(figure.get(1).copied()),
                ]);
                rows.push(row);
            }
        }
    }
    Table {
        title: "Control profiles and smoothness".into(),
        columns,
        rows,
        best: Vec::new(),
        notes: vec![
            "variable z: thrust (N) of the network as z varies about the target, other states at \
             the target; variable x: pitch rate (rad/s) as x varies (the paper's Fig. 7). \
             variable smoothness: figures of the controls flown in Algorithm 1 — total variation \
             per second and mean squared second difference — for thrust and pitch rate. Only the \
             cells of the quadcopter, whose target is fixed, have these profiles."
                .into(),
        ],
    }
}

/// The body and content type of a table in a format.
pub fn render(table: &Table, format: Format) -> (String, &'static str) {
    match format {
        Format::Json => (
            serde_json::to_string(table).unwrap_or_default(),
            "application/json",
        ),
        Format::Csv => (table.to_csv(), "text/csv; charset=utf-8"),
        Format::Markdown => (table.to_markdown(), "text/markdown; charset=utf-8"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Table {
        Table {
            title: "t".into(),
            columns: vec!["name".into(), "a".into(), "b".into()],
            rows: vec![
                vec![json!("relu, \"x\""), json!(0.1 + 0.2), Value::Null],
                vec![json!("softplus"), json!(1e-7), json!(3)],
            ],
            best: vec![(1, 1)],
            notes: vec![],
        }
    }

    /// Parses the CSV this module writes (RFC 4180 quoting) back into JSON values.
    fn parse_csv(text: &str) -> Vec<Vec<Value>> {
        let mut rows = Vec::new();
        for line in text.split("\r\n").filter(|l| !l.is_empty()).skip(1) {
            let (mut fields, mut field, mut quoted, mut chars) =
                (Vec::new(), String::new(), false, line.chars().peekable());
            let mut was_quoted = false;
            while let Some(ch) = chars.next() {
                match (ch, quoted) {
                    ('"', true) if chars.peek() == Some(&'"') => {
                        field.push('"');
                        chars.next();
                    }
                    ('"', _) => {
                        quoted = !quoted;
                        was_quoted = true;
                    }
                    (',', false) => {
                        fields.push((std::mem::take(&mut field), was_quoted));
                        was_quoted = false;
                    }
                    (ch, _) => field.push(ch),
                }
            }
            fields.push((field, was_quoted));
            rows.push(
                fields
                    .into_iter()
                    .map(|(f, q)| {
                        if f.is_empty() && !q {
                            Value::Null
                        } else if q {
                            json!(f)
                        } else {
                            serde_json::from_str(&f).unwrap_or(json!(f))
                        }
                    })
                    .collect(),
            );
        }
        rows
    }

    #[test]
    fn csv_parses_back_to_the_json_values() {
        let t = sample();
        assert_eq!(parse_csv(&t.to_csv()), t.rows);
        assert!(t.to_csv().starts_with("name,a,b\r\n"));
    }

    #[test]
    fn markdown_marks_the_best_and_rounds() {
        let md = sample().to_markdown();
        assert!(md.contains("| name | a | b |"), "{md}");
        assert!(md.contains("**1.000e-7**"), "{md}");
        assert!(md.contains("| softplus |"), "{md}");
        assert!(md.contains("0.3000"), "{md}");
    }

    #[test]
    fn best_per_width_picks_the_lowest_of_each_width_and_activation() {
        let nets = vec![
            ("relu".to_owned(), 50, 1),
            ("relu".to_owned(), 50, 2),
            ("relu".to_owned(), 100, 1),
            ("softplus".to_owned(), 50, 1),
        ];
        let rows = vec![
            vec![json!(0.3)],
            vec![json!(0.2)],
            vec![Value::Null],
            vec![json!(0.5)],
        ];
        assert_eq!(best_per_width(&nets, &rows, 0..1), vec![(1, 0), (3, 0)]);
    }

    /// A cell evaluated on `problem` (an empty target where its goals are sampled) with a
    /// success rate of `rate`.
    fn evaluated(dataset: &str, problem: &str, target: Vec<f64>, rate: f64) -> Cell {
        use fleet_types::evaluation::optimality::Optimality;
        use fleet_types::evaluation::success::Success;
        Cell {
            idx: 0,
            dataset: dataset.into(),
            units: 64,
            layers: 2,
            activation: "relu".into(),
            test: None,
            evaluation: Some(Evaluation {
                problem: problem.into(),
                objective: dataset.into(),
                target,
                nodes: 36,
                trajectory_ids: vec![0],
                optimality: Optimality {
                    objective: dataset.into(),
                    trajectories: 1,
                    relative_error: None,
                    failures: Vec::new(),
                    per_trajectory: Vec::new(),
                },
                success: Some(Success {
                    flights: 4,
                    succeeded: (4.0 * rate) as usize,
                    early: 0,
                    rate,
                    horizon: 20.0,
                    not_before_s: 0.5,
                    arrival_time: None,
                    failures: Vec::new(),
                }),
                equilibrium: EquilibriumOutcome::NotFound("sampled goals".into()),
                stability: None,
                profiles: None,
                smoothness: None,
                settings: Default::default(),
                seconds: 0.0,
            }),
        }
    }

    /// A family of a problem with sampled goals gains GCImOpt's success rate; the
    /// quadcopter's (a fixed target) keeps the paper's columns.
    #[test]
    fn the_success_rate_is_a_column_where_goals_are_sampled() {
        let cells = [
            evaluated("energy-time", "cartpole", Vec::new(), 0.75),
            evaluated("qoc", "quadcopter", vec![0.0; 5], 1.0),
        ];
        let labels = ["energy-time".to_owned(), "qoc".to_owned()];
        let t = optimality(&labels, &cells);
        let success = t
            .columns
            .iter()
            .position(|c| c == "energy-time_success_pct")
            .expect("the cart-pole's family has a success column");
        assert!(!t.columns.iter().any(|c| c == "qoc_success_pct"));
        assert_eq!(t.columns.len(), 3 + 7 + 6);
        assert_eq!(t.rows[0][success], json!(75.0));
        // The qoc family's columns follow the success column, in their usual order.
        assert_eq!(t.columns[success + 1], "qoc_mae");
    }
}
