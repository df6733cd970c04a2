//! The coordinator's modules form layers that only look down (docs/ARCHITECTURE.md): each
//! module may name, through `crate::`, only the modules listed before it. The crate root
//! (`lib.rs`) holds the shared state and wires the layers together, so it is not checked,
//! and neither are unit tests.

use std::collections::BTreeSet;
use std::path::Path;

/// Lowest first.
const LAYERS: &[&str] = &[
    "error",
    "paths",
    "store",
    "storage",
    "auth",
    "config",
    "metrics",
    "lease",
    "shard",
    "preset",
    "spec",
    "solver_queue",
    "training_queue",
    "idempotency",
    "dataset",
    "sweep",
    "aggregation",
    "ingest",
    "results",
    "lifecycle",
    "tables",
    "flights",
    "grpc",
    "api",
    "bench",
    "cli",
];

/// The modules a source file names: `crate::m` and the `m` of `use crate::{m, m::x}`.
fn named_modules(source: &str) -> BTreeSet<String> {
    let mut named = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    for (i, _) in source.match_indices("crate::") {
        let rest = &source[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                named.insert(ident(item.trim()));
            }
        } else {
            named.insert(ident(rest));
        }
    }
    named
}

/// The module a file under `src/` belongs to: `api/x.rs` and `api/mod.rs` are `api`.
fn module_of(relative: &Path) -> String {
    let first = relative
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    first.trim_end_matches(".rs").to_owned()
}

#[test]
fn modules_only_name_the_layers_below_them() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    let mut dirs = vec![src.clone()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                files.push(path);
            }
        }
    }
    let mut violations = Vec::new();
    let mut seen = BTreeSet::new();
    for file in files {
        let relative = file.strip_prefix(&src).unwrap().to_owned();
        let module = module_of(&relative);
        if module == "lib" || module == "main" {
            continue;
        }
        seen.insert(module.clone());
        let Some(rank) = LAYERS.iter().position(|m| *m == module) else {
            violations.push(format!(
                "{}: module `{module}` has no layer",
                relative.display()
            ));
            continue;
        };
        let source = std::fs::read_to_string(&file).unwrap();
        // Tests may build their fixtures with anything.
        let source = source.split("#[cfg(test)]").next().unwrap_or_default();
        for named in named_modules(source) {
            if let Some(other) = LAYERS.iter().position(|m| *m == named)
                && other >= rank
                && named != module
            {
                violations.push(format!(
                    "{}: `{module}` names `{named}`, which is not below it",
                    relative.display()
                ));
            }
        }
    }
    assert!(violations.is_empty(), "{}", violations.join("\n"));
    for m in LAYERS {
        assert!(
            seen.contains(*m) || *m == "spec",
            "layer `{m}` has no module"
        );
    }
}
