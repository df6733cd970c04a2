//! The figures Tailor & Izzo published, as data: `coordinator/data/paper_results.csv`,
//! transcribed from the paper's LaTeX source, one row per value, each naming its table.

use std::sync::OnceLock;

/// The paper's tables that a run can be compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PaperTable {
    /// Table 5: test MAE of the ReLU networks (normalised, u1 in N, u2 in rad/s).
    Table5,
    /// The ReLU / softplus comparison of normalised test MAE.
    Softplus,
    /// The optimality table: MAE and Algorithm 1's relative optimality of the 100-unit nets.
    Optimality,
    /// Table 1: equilibrium distance and stability times of the 100-unit nets.
    Table1,
}

impl PaperTable {
    pub const ALL: [Self; 4] = [Self::Table5, Self::Softplus, Self::Optimality, Self::Table1];

    pub fn name(self) -> &'static str {
        match self {
            Self::Table5 => "table5",
            Self::Softplus => "softplus",
            Self::Optimality => "optimality",
            Self::Table1 => "table1",
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            Self::Table5 => "Table 5: test MAE",
            Self::Softplus => "Softplus table: normalised test MAE, ReLU and softplus",
            Self::Optimality => "Optimality table: relative optimality (Algorithm 1)",
            Self::Table1 => "Table 1: equilibrium distance and stability time",
        }
    }

    fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// One published value.
#[derive(Debug, Clone, PartialEq)]
pub struct Published {
    pub table: PaperTable,
    /// `qoc` or `toc`.
    pub objective: String,
    /// `relu` or `softplus`.
    pub activation: String,
    pub units: usize,
    pub layers: usize,
    /// `mae_normalised`, `mae_u1`, `mae_u2`, `optimality_pct`, `equilibrium_distance_m` or
    /// `stability_time_s_r1e-1` … `stability_time_s_r1e-5`.
    pub metric: String,
    pub value: f64,
    /// The value as printed in the paper (its trailing zeros kept).
    pub text: String,
}

const CSV: &str = include_str!("../../data/paper_results.csv");

/// Every published value, in the file's order.
pub fn published() -> &'static [Published] {
    static ROWS: OnceLock<Vec<Published>> = OnceLock::new();
    ROWS.get_or_init(|| {
        CSV.lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, line)| {
                parse_row(line)
                    .unwrap_or_else(|| panic!("paper_results.csv line {}: {line:?}", i + 2))
            })
            .collect()
    })
}

fn parse_row(line: &str) -> Option<Published> {
    let f: Vec<&str> = line.split(',').collect();
    let [table, objective, activation, units, layers, metric, value] = f.as_slice() else {
        return None;
    };
    Some(Published {
        table: PaperTable::parse(table)?,
        objective: (*objective).to_owned(),
        activation: (*activation).to_owned(),
        units: units.parse().ok()?,
        layers: layers.parse().ok()?,
        metric: (*metric).to_owned(),
        value: value.parse().ok()?,
        text: (*value).to_owned(),
    })
}

/// The published values of one network in one table, in the file's (the paper's) order.
pub fn of<'a>(
    table: PaperTable,
    objective: &'a str,
    activation: &'a str,
    units: usize,
    layers: usize,
) -> impl Iterator<Item = &'static Published> + 'a {
    published().iter().filter(move |p| {
        p.table == table
            && p.objective == objective
            && p.activation == activation
            && p.units == units
            && p.layers == layers
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn value(
        table: PaperTable,
        objective: &str,
        activation: &str,
        net: (usize, usize),
        metric: &str,
    ) -> f64 {
        of(table, objective, activation, net.0, net.1)
            .find(|p| p.metric == metric)
            .unwrap_or_else(|| panic!("{table:?} {objective} {activation} {net:?} {metric}"))
            .value
    }

    #[test]
    fn a_handful_of_values_match_the_papers_text() {
        // Table 5: "100-3 & 0.0070 & 0.0516 & 0.0909 &  & 0.0185 & 0.1465 & 0.1040 \\"
        let t5 = PaperTable::Table5;
        assert_eq!(value(t5, "qoc", "relu", (100, 3), "mae_normalised"), 0.0070);
        assert_eq!(value(t5, "qoc", "relu", (100, 3), "mae_u1"), 0.0516);
        assert_eq!(value(t5, "qoc", "relu", (100, 3), "mae_u2"), 0.0909);
        assert_eq!(value(t5, "toc", "relu", (100, 3), "mae_normalised"), 0.0185);
        // Softplus: "100-3 & 0.0070 & 0.0072 & & 0.0185 & 0.0219 \\"
        let sp = PaperTable::Softplus;
        assert_eq!(
            value(sp, "qoc", "softplus", (100, 3), "mae_normalised"),
            0.0072
        );
        assert_eq!(
            value(sp, "toc", "softplus", (100, 3), "mae_normalised"),
            0.0219
        );
        assert_eq!(
            value(sp, "qoc", "softplus", (50, 7), "mae_normalised"),
            0.0063
        );
        // Optimality: "100-3 & 0.0070 & 0.199 & & 0.0185 & 0.605 \\"
        let op = PaperTable::Optimality;
        assert_eq!(value(op, "qoc", "relu", (100, 3), "optimality_pct"), 0.199);
        assert_eq!(value(op, "toc", "relu", (100, 1), "optimality_pct"), 2.475);
        // Table 1, QOC: "100-3 & 0.0025 & 2.453 & 2.509 & 3.094 & 3.634 & 4.421 \\"
        let t1 = PaperTable::Table1;
        assert_eq!(
            value(t1, "qoc", "relu", (100, 3), "equilibrium_distance_m"),
            0.0025
        );
        assert_eq!(
            value(t1, "qoc", "relu", (100, 3), "stability_time_s_r1e-5"),
            4.421
        );
        // Table 1, TOC: "100-1 & 0.1058 & 3.021 & 6.003 & 9.252 & 12.454 & 15.398 \\"
        assert_eq!(
            value(t1, "toc", "relu", (100, 1), "stability_time_s_r1e-1"),
            3.021
        );
        assert_eq!(
            value(t1, "toc", "relu", (100, 1), "equilibrium_distance_m"),
            0.1058
        );
    }

    #[test]
    fn every_table_is_complete() {
        let count = |t| published().iter().filter(|p| p.table == t).count();
        // 5 widths × 10 depths × 2 objectives × 3 figures.
        assert_eq!(count(PaperTable::Table5), 300);
        // 3 widths × 10 depths × 2 objectives × 2 activations.
        assert_eq!(count(PaperTable::Softplus), 120);
        // 10 depths × 2 objectives × (MAE, optimality).
        assert_eq!(count(PaperTable::Optimality), 40);
        // 5 depths × 2 objectives × (distance + 5 radii).
        assert_eq!(count(PaperTable::Table1), 60);
    }

    /// Where the paper's source is beside the checkout (`shared/paper/`, as CI lays it),
    /// every transcribed value must stand in its network's row of its table.
    #[test]
    fn every_value_stands_in_its_row_of_the_papers_source() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/paper");
        let Some(tex) = std::fs::read_dir(&dir).ok().and_then(|entries| {
            entries
                .filter_map(|e| e.ok())
                .find(|e| e.path().extension().is_some_and(|x| x == "tex"))
                .and_then(|e| std::fs::read_to_string(e.path()).ok())
        }) else {
            eprintln!(
                "{} has no paper source; only the literal checks ran",
                dir.display()
            );
            return;
        };
        for p in published() {
            let label = match p.table {
                PaperTable::Table5 => "5",
                PaperTable::Softplus => "softplus",
                PaperTable::Optimality => "optimality",
                PaperTable::Table1 => "1",
            };
            let end = tex
                .find(&format!("\\label{{table:{label}}}"))
                .expect("table label");
            let mut block = &tex[tex[..end].rfind("\\begin{table}").expect("table start")..end];
            if p.table == PaperTable::Table1 {
                let toc = block.find("textbf{TOC}").expect("TOC section of Table 1");
                block = if p.objective == "qoc" {
                    &block[..toc]
                } else {
                    &block[toc..]
                };
            }
            let net = format!("{}-{}", p.units, p.layers);
            let row = block
                .lines()
                .map(str::trim)
                .find(|l| l.split(['&', '\\', ' ']).next() == Some(net.as_str()))
                .unwrap_or_else(|| panic!("{:?}: no row {net}", p.table));
            assert!(
                row.split('&').any(|cell| cell.contains(&p.text)),
                "{:?} {} {} {net} {}: {} is not in {row:?}",
                p.table,
                p.objective,
                p.activation,
                p.metric,
                p.text
            );
        }
    }
}
