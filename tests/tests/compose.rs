//! `docker-compose.yml` and the `Dockerfile`, checked without a Docker engine.
//!
//! The compose file is parsed as YAML (with compose's `${VAR:-default}` interpolation resolved
//! to the defaults) and held against what the project really is: the flags and environment
//! variables of the binaries' `--help`, the coordinator's default listen addresses, and the
//! Dockerfile's stages, build arguments, installed packages and copied binaries. Each test names
//! the rule it holds and the service or line that breaks it.

use serde_yaml_ng::{Mapping, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const SERVICES: [&str; 3] = ["coordinator", "worker", "trainer"];
/// Environment variables the images or the NVIDIA runtime read, not the binaries' clap flags.
const ENV_OUTSIDE_CLAP: [&str; 3] = [
    "RUST_LOG",
    "NVIDIA_DRIVER_CAPABILITIES",
    "NVIDIA_VISIBLE_DEVICES",
];

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lies in the workspace")
}

fn read(path: &str) -> String {
    let path = workspace().join(path);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

fn compose() -> &'static Value {
    static COMPOSE: OnceLock<Value> = OnceLock::new();
    COMPOSE.get_or_init(|| {
        let value: Value = serde_yaml_ng::from_str(&read("docker-compose.yml"))
            .expect("docker-compose.yml is YAML");
        interpolate_all(value)
    })
}

/// Compose's variable interpolation with nothing set: `${X:-d}` and `${X-d}` become `d`,
/// `${X}` and `$X` become empty, `$$` is a literal `$`.
fn interpolate(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        if let Some(after) = after.strip_prefix('$') {
            out.push('$');
            rest = after;
        } else if let Some(body) = after.strip_prefix('{') {
            let end = body
                .find('}')
                .unwrap_or_else(|| panic!("unclosed ${{ in {s:?}"));
            let expr = &body[..end];
            if let Some((_, default)) = expr.split_once(":-").or_else(|| expr.split_once('-')) {
                out.push_str(default);
            }
            rest = &body[end + 1..];
        } else {
            let name_len = after
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .unwrap_or(after.len());
            rest = &after[name_len..];
        }
    }
    out.push_str(rest);
    out
}

fn interpolate_all(value: Value) -> Value {
    match value {
        Value::String(s) => Value::String(interpolate(&s)),
        Value::Sequence(items) => Value::Sequence(items.into_iter().map(interpolate_all).collect()),
        Value::Mapping(map) => Value::Mapping(
            map.into_iter()
                .map(|(k, v)| (k, interpolate_all(v)))
                .collect(),
        ),
        other => other,
    }
}

fn service(name: &str) -> &'static Mapping {
    compose()
        .get("services")
        .and_then(|s| s.get(name))
        .and_then(Value::as_mapping)
        .unwrap_or_else(|| panic!("docker-compose.yml has no service `{name}`"))
}

fn string(value: &Value, what: &str) -> String {
    match value {
        Value::String(s) => s.clone(),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        other => panic!("{what}: expected a scalar, found {other:?}"),
    }
}

fn strings(value: Option<&Value>, what: &str) -> Vec<String> {
    match value {
        None => Vec::new(),
        Some(Value::Sequence(items)) => items.iter().map(|v| string(v, what)).collect(),
        Some(other) => panic!("{what}: expected a list (exec form), found {other:?}"),
    }
}

/// `command:` in exec form; its first word is the binary.
fn command(name: &str) -> Vec<String> {
    let command = strings(
        service(name).get("command"),
        &format!("services.{name}.command"),
    );
    assert!(
        !command.is_empty(),
        "services.{name}.command is empty: the image has no ENTRYPOINT, the command names the binary"
    );
    command
}

fn binary(name: &str) -> String {
    command(name)[0].clone()
}

fn environment(name: &str) -> BTreeMap<String, String> {
    let what = format!("services.{name}.environment");
    match service(name).get("environment") {
        None => BTreeMap::new(),
        Some(Value::Mapping(map)) => map
            .iter()
            .map(|(k, v)| {
                let value = if v.is_null() {
                    String::new()
                } else {
                    string(v, &what)
                };
                (string(k, &what), value)
            })
            .collect(),
        Some(Value::Sequence(items)) => items
            .iter()
            .map(|item| {
                let item = string(item, &what);
                let (k, v) = item.split_once('=').unwrap_or((&item, ""));
                (k.to_owned(), v.to_owned())
            })
            .collect(),
        Some(other) => panic!("{what}: expected a mapping or list, found {other:?}"),
    }
}

/// The value of `--flag V` or `--flag=V` in a command.
fn flag_value(command: &[String], flag: &str) -> Option<String> {
    let prefix = format!("{flag}=");
    command.iter().enumerate().find_map(|(i, arg)| {
        if arg == flag {
            Some(
                command
                    .get(i + 1)
                    .unwrap_or_else(|| panic!("{flag} without a value in {command:?}"))
                    .clone(),
            )
        } else {
            arg.strip_prefix(&prefix).map(str::to_owned)
        }
    })
}

/// What a service sets for one setting: its flag, else its environment variable.
fn setting(name: &str, flag: &str, env: &str) -> Option<String> {
    flag_value(&command(name), flag).or_else(|| environment(name).get(env).cloned())
}

/// A setting as the binary will see it: set by the service, else the default its `--help` shows.
fn effective(name: &str, flag: &str, env: &str) -> String {
    setting(name, flag, env).unwrap_or_else(|| {
        help_default(&help(name), flag).unwrap_or_else(|| {
            panic!("services.{name} sets neither {flag} nor {env}, and --help shows no default")
        })
    })
}

/// `<binary> [subcommand] --help` for the command a service runs.
fn help(name: &str) -> String {
    let command = command(name);
    let binaries = system_tests::binaries();
    let path = match command[0].as_str() {
        "coordinator" => &binaries.coordinator,
        "worker" => &binaries.worker,
        "trainer" => &binaries.trainer,
        other => panic!("services.{name} runs `{other}`, not one of the workspace's binaries"),
    };
    let mut run = Command::new(path);
    if let Some(sub) = command.get(1).filter(|a| !a.starts_with('-')) {
        run.arg(sub);
    }
    let output = run.arg("--help").output().expect("the binary runs");
    assert!(
        output.status.success(),
        "`{}` --help failed for services.{name}: {}",
        command[0],
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).expect("--help is UTF-8")
}

/// Every `--long-flag` that a help text documents.
fn help_flags(help: &str) -> BTreeSet<String> {
    help.split(|c: char| c.is_whitespace() || c == ',' || c == '[' || c == '=')
        .filter(|w| w.starts_with("--") && w.len() > 2)
        .map(|w| {
            w.trim_end_matches(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
                .to_owned()
        })
        .collect()
}

/// Every variable a help text lists as `[env: NAME=...]`.
fn help_env(help: &str) -> BTreeSet<String> {
    help.split("[env: ")
        .skip(1)
        .filter_map(|rest| rest.split_once('=').map(|(name, _)| name.trim().to_owned()))
        .collect()
}

/// The `[default: X]` of one flag: searched from the flag's line to the next option's line.
fn help_default(help: &str, flag: &str) -> Option<String> {
    let lines: Vec<&str> = help.lines().collect();
    let start = lines.iter().position(|l| {
        l.trim_start()
            .split([' ', ','])
            .any(|w| w == flag || w.starts_with(&format!("{flag}=")))
    })?;
    let block = std::iter::once(lines[start])
        .chain(
            lines[start + 1..]
                .iter()
                .copied()
                .take_while(|l| !l.trim_start().starts_with('-')),
        )
        .collect::<Vec<_>>()
        .join(" ");
    let (_, rest) = block.split_once("[default: ")?;
    rest.split_once(']').map(|(v, _)| v.to_owned())
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit_once(':')
        .and_then(|(_, p)| p.parse().ok())
        .unwrap_or_else(|| panic!("{addr:?} has no port"))
}

/// `ports:` entries as (published host port if any, container port).
fn ports(name: &str) -> Vec<(Option<String>, u16)> {
    let what = format!("services.{name}.ports");
    let Some(Value::Sequence(items)) = service(name).get("ports") else {
        return Vec::new();
    };
    items
        .iter()
        .map(|item| match item {
            Value::Mapping(m) => (
                m.get("published").map(|p| string(p, &what)),
                string(
                    m.get("target").expect("a long-form port has a target"),
                    &what,
                )
                .parse()
                .expect("a port number"),
            ),
            other => {
                let spec = string(other, &what);
                let spec = spec.split('/').next().unwrap_or_default();
                let (host, container) = match spec.rsplit_once(':') {
                    Some((host, container)) => (Some(host.to_owned()), container),
                    None => (None, spec),
                };
                let container = container
                    .parse()
                    .unwrap_or_else(|_| panic!("{what}: {spec:?} is not HOST:CONTAINER"));
                (host, container)
            }
        })
        .collect()
}

/// `volumes:` entries as (source or None for an anonymous volume, target).
fn volumes(name: &str) -> Vec<(Option<String>, String)> {
    let what = format!("services.{name}.volumes");
    strings(service(name).get("volumes"), &what)
        .into_iter()
        .map(|v| {
            let mut parts = v.split(':');
            let first = parts.next().unwrap_or_default().to_owned();
            match parts.next() {
                Some(target) => (Some(first), target.to_owned()),
                None => (None, first),
            }
        })
        .collect()
}

/// Where each secret a service lists is mounted.
fn secret_mounts(name: &str) -> BTreeMap<String, String> {
    let what = format!("services.{name}.secrets");
    let Some(Value::Sequence(items)) = service(name).get("secrets") else {
        return BTreeMap::new();
    };
    items
        .iter()
        .map(|item| match item {
            Value::Mapping(m) => {
                let source = string(m.get("source").expect("a secret has a source"), &what);
                let target = m
                    .get("target")
                    .map(|t| string(t, &what))
                    .unwrap_or_else(|| source.clone());
                let target = if target.starts_with('/') {
                    target
                } else {
                    format!("/run/secrets/{target}")
                };
                (source, target)
            }
            other => {
                let source = string(other, &what);
                let target = format!("/run/secrets/{source}");
                (source, target)
            }
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The Dockerfile, parsed into stages of (INSTRUCTION, arguments).

struct Stage {
    name: String,
    from: String,
    instructions: Vec<(String, String)>,
}

struct Dockerfile {
    global_args: BTreeMap<String, String>,
    stages: Vec<Stage>,
}

impl Dockerfile {
    fn parse(text: &str) -> Self {
        let mut logical = Vec::new();
        let mut current = String::new();
        for line in text.lines() {
            let trimmed = line.trim();
            // Comment lines are dropped, inside a continued instruction too.
            if trimmed.starts_with('#') || (trimmed.is_empty() && current.is_empty()) {
                continue;
            }
            match trimmed.strip_suffix('\\') {
                Some(head) => {
                    current.push_str(head);
                    current.push(' ');
                }
                None => {
                    current.push_str(trimmed);
                    logical.push(std::mem::take(&mut current));
                }
            }
        }
        let mut file = Dockerfile {
            global_args: BTreeMap::new(),
            stages: Vec::new(),
        };
        for line in logical {
            let (keyword, args) = line.split_once(char::is_whitespace).unwrap_or((&line, ""));
            let keyword = keyword.to_ascii_uppercase();
            let args = args.trim().to_owned();
            if keyword == "FROM" {
                let words: Vec<&str> = args
                    .split_whitespace()
                    .filter(|w| !w.starts_with("--"))
                    .collect();
                let from = file.substitute(words[0]);
                let name = match words.get(1) {
                    Some(a) if a.eq_ignore_ascii_case("as") => words[2].to_owned(),
                    _ => format!("stage-{}", file.stages.len()),
                };
                file.stages.push(Stage {
                    name,
                    from,
                    instructions: Vec::new(),
                });
            } else if let Some(stage) = file.stages.last_mut() {
                stage.instructions.push((keyword, args));
            } else if keyword == "ARG" {
                let (name, default) = args.split_once('=').unwrap_or((&args, ""));
                file.global_args
                    .insert(name.to_owned(), default.trim_matches('"').to_owned());
            }
        }
        file
    }

    /// `${NAME}` and `$NAME` in a FROM line, from the global ARG defaults.
    fn substitute(&self, s: &str) -> String {
        let mut out = s.to_owned();
        for (name, value) in &self.global_args {
            out = out
                .replace(&format!("${{{name}}}"), value)
                .replace(&format!("${name}"), value);
        }
        out
    }

    fn stage(&self, name: &str) -> &Stage {
        self.stages
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("the Dockerfile has no stage `{name}`"))
    }

    /// A stage and the stages it is built FROM, nearest first.
    fn chain(&self, name: &str) -> Vec<&Stage> {
        let mut chain = vec![self.stage(name)];
        while let Some(parent) = self
            .stages
            .iter()
            .find(|s| s.name == chain[chain.len() - 1].from)
        {
            chain.push(parent);
        }
        chain
    }

    /// The base image under a stage's chain.
    fn base_image(&self, name: &str) -> String {
        self.chain(name).last().expect("a chain").from.clone()
    }

    fn runs<'a>(&self, chain: &[&'a Stage]) -> Vec<&'a str> {
        chain
            .iter()
            .flat_map(|s| s.instructions.iter())
            .filter(|(k, _)| k == "RUN")
            .map(|(_, a)| a.as_str())
            .collect()
    }

    /// The packages `apt-get install` puts into a stage or the stages under it.
    fn apt_packages(&self, name: &str) -> BTreeSet<String> {
        self.runs(&self.chain(name))
            .iter()
            .flat_map(|run| run.split("&&"))
            .filter_map(|cmd| cmd.split_once("apt-get install").map(|(_, p)| p))
            .flat_map(|p| p.split_whitespace())
            .filter(|w| !w.starts_with('-'))
            .map(str::to_owned)
            .collect()
    }

    /// Files a stage (or the stages under it) copies from another stage, as
    /// (from stage, source path, destination).
    fn copied(&self, name: &str) -> Vec<(String, String, String)> {
        let mut copied = Vec::new();
        for stage in self.chain(name) {
            for (keyword, args) in &stage.instructions {
                if keyword != "COPY" {
                    continue;
                }
                let words: Vec<&str> = args.split_whitespace().collect();
                let Some(from) = words.iter().find_map(|w| w.strip_prefix("--from=")) else {
                    continue;
                };
                let paths: Vec<&str> = words
                    .iter()
                    .copied()
                    .filter(|w| !w.starts_with("--"))
                    .collect();
                let (dest, sources) = paths.split_last().expect("COPY has a destination");
                for source in sources {
                    copied.push((from.to_owned(), (*source).to_owned(), (*dest).to_owned()));
                }
            }
        }
        copied
    }
}

fn dockerfile() -> &'static Dockerfile {
    static FILE: OnceLock<Dockerfile> = OnceLock::new();
    FILE.get_or_init(|| Dockerfile::parse(&read("Dockerfile")))
}

fn build(name: &str) -> &'static Mapping {
    service(name)
        .get("build")
        .and_then(Value::as_mapping)
        .unwrap_or_else(|| panic!("services.{name}.build is not a mapping with a target"))
}

fn build_target(name: &str) -> String {
    string(
        build(name)
            .get("target")
            .unwrap_or_else(|| panic!("services.{name}.build has no target")),
        "build.target",
    )
}

fn build_args(name: &str) -> BTreeMap<String, String> {
    match build(name).get("args") {
        None => BTreeMap::new(),
        Some(Value::Mapping(m)) => m
            .iter()
            .map(|(k, v)| (string(k, "build.args"), string(v, "build.args")))
            .collect(),
        Some(other) => panic!("services.{name}.build.args: expected a mapping, found {other:?}"),
    }
}

// ---------------------------------------------------------------------------------------------

#[test]
fn each_service_builds_its_binary_from_the_dockerfile() {
    let file = dockerfile();
    let mut images: BTreeMap<String, (&str, &Mapping)> = BTreeMap::new();
    for name in SERVICES {
        let build = build(name);
        let context = build
            .get("context")
            .map_or(".".into(), |c| string(c, "context"));
        assert_eq!(
            workspace().join(&context).canonicalize().ok(),
            workspace().canonicalize().ok(),
            "services.{name}.build.context must be the workspace root (the Dockerfile copies it)"
        );
        let dockerfile_name = build
            .get("dockerfile")
            .map_or("Dockerfile".into(), |d| string(d, "dockerfile"));
        assert_eq!(
            dockerfile_name, "Dockerfile",
            "services.{name} builds another Dockerfile"
        );
        let target = build_target(name);
        file.stage(&target);
        // Build args must be ARGs the Dockerfile declares, or they are silently ignored.
        let declared: BTreeSet<&str> = file
            .stages
            .iter()
            .flat_map(|s| s.instructions.iter())
            .filter(|(k, _)| k == "ARG")
            .map(|(_, a)| a.split('=').next().unwrap_or_default())
            .collect();
        for arg in build_args(name).keys() {
            assert!(
                declared.contains(arg.as_str()),
                "services.{name}.build.args.{arg} is not an ARG of the Dockerfile"
            );
        }
        // Services that share an image tag must build it the same way.
        let image = string(
            service(name)
                .get("image")
                .unwrap_or_else(|| panic!("services.{name} has no image tag")),
            "image",
        );
        if let Some((other, other_build)) = images.insert(image.clone(), (name, build)) {
            assert_eq!(
                other_build, build,
                "services.{other} and services.{name} tag {image} but build it differently"
            );
        }

        // The binary the command runs is on PATH in the target stage, copied from a stage
        // whose release build makes it.
        let bin = binary(name);
        let copied = file.copied(&target);
        let (from, source, dest) = copied
            .iter()
            .find(|(_, source, _)| Path::new(source).file_name() == Some(bin.as_ref()))
            .unwrap_or_else(|| {
                panic!("stage `{target}` (services.{name}) does not COPY the `{bin}` binary")
            });
        assert!(
            ["/usr/local/bin", "/usr/local/bin/", "/usr/bin", "/usr/bin/"].contains(&dest.as_str()),
            "`{bin}` is copied to {dest}, not onto PATH"
        );
        let builder = file.chain(from);
        let runs = file.runs(&builder);
        let cargo_builds: Vec<&&str> = runs
            .iter()
            .filter(|r| r.contains("cargo build") && r.contains("--release"))
            .collect();
        let builds_it = cargo_builds.iter().any(|r| {
            // Only the `cargo build` command of the RUN line, not the others it chains.
            let cargo = r
                .split("&&")
                .find(|c| c.contains("cargo build"))
                .unwrap_or_default();
            let words: Vec<&str> = cargo.split_whitespace().collect();
            let all = !words.iter().any(|w| *w == "-p" || *w == "--package")
                && (words.contains(&"--bins") || words.contains(&"--workspace"));
            let named = words
                .windows(2)
                .any(|w| ["-p", "--package", "--bin"].contains(&w[0]) && w[1] == bin);
            all || named
        });
        assert!(
            builds_it,
            "stage `{from}` has no `cargo build --release` of `{bin}`: {cargo_builds:?}"
        );
        let release_path = format!("target/release/{bin}");
        assert!(
            source.contains(&release_path) || runs.iter().any(|r| r.contains(&release_path)),
            "`{source}` in stage `{from}` is not the release build {release_path}"
        );
        assert!(
            file.base_image(&target).starts_with("debian:")
                && file.base_image(&target).ends_with("-slim"),
            "stage `{target}` is not based on a debian slim image but {}",
            file.base_image(&target)
        );
    }
}

#[test]
fn dockerfile_caches_the_dependencies_in_their_own_layer() {
    let file = dockerfile();
    let (from, _, _) = file
        .copied(&build_target("coordinator"))
        .into_iter()
        .find(|(_, s, _)| s.ends_with("/coordinator"))
        .expect("the runtime image copies the coordinator");
    let builder = file.stage(&from);
    let position = |what: &dyn Fn(&str, &str) -> bool| {
        builder.instructions.iter().position(|(k, a)| what(k, a))
    };
    let sources = position(&|k, a| k == "COPY" && a.split_whitespace().next() == Some("."))
        .unwrap_or_else(|| panic!("stage `{from}` never copies the whole source tree (COPY . .)"));
    let dependencies = position(&|k, a| {
        k == "RUN" && (a.contains("cargo chef cook") || a.contains("cargo fetch"))
    })
    .unwrap_or_else(|| panic!("stage `{from}` has no dependency layer (cargo chef cook)"));
    let release =
        position(&|k, a| k == "RUN" && a.contains("cargo build") && a.contains("--release"))
            .unwrap_or_else(|| panic!("stage `{from}` has no cargo build --release"));
    assert!(
        dependencies < sources && sources < release,
        "stage `{from}` must build dependencies before it copies the sources, and the binaries after"
    );
    assert!(
        builder.instructions[release].1.contains("--locked"),
        "the release build must use Cargo.lock as committed (--locked)"
    );
    // The cook and the build must ask for the same features, or the cached layer is rebuilt.
    let features = |i: usize| {
        let a = &builder.instructions[i].1;
        a.split_once("--features")
            .map(|(_, f)| f.split_whitespace().next().unwrap_or_default().to_owned())
    };
    assert_eq!(
        features(dependencies),
        features(release),
        "the dependency layer and the release build select different features"
    );
    let ignore = read(".dockerignore");
    for path in ["target", ".git"] {
        assert!(
            ignore.lines().any(|l| l.trim() == path),
            ".dockerignore must leave `{path}` out of the build context"
        );
    }
}

#[test]
fn every_flag_and_environment_variable_exists_in_the_binaries_help() {
    for name in SERVICES {
        let help = help(name);
        let flags = help_flags(&help);
        let env = help_env(&help);
        assert!(
            !flags.is_empty() && !env.is_empty(),
            "found no flags or env vars in the help of services.{name}:\n{help}"
        );
        for arg in command(name).iter().filter(|a| a.starts_with("--")) {
            let flag = arg.split('=').next().unwrap_or_default();
            assert!(
                flags.contains(flag),
                "services.{name} passes {flag}, which `{}` --help does not list: {flags:?}",
                binary(name)
            );
        }
        for var in environment(name).keys() {
            assert!(
                env.contains(var) || ENV_OUTSIDE_CLAP.contains(&var.as_str()),
                "services.{name} sets {var}, which `{}` --help does not list: {env:?}",
                binary(name)
            );
        }
    }
}

#[test]
fn coordinator_publishes_its_listen_ports_and_the_fleet_dials_its_grpc_port() {
    let http = effective("coordinator", "--http-addr", "COORDINATOR_HTTP_ADDR");
    let grpc = effective("coordinator", "--grpc-addr", "COORDINATOR_GRPC_ADDR");
    for addr in [&http, &grpc] {
        let ip = addr.rsplit_once(':').map(|(ip, _)| ip).unwrap_or_default();
        assert!(
            ["0.0.0.0", "[::]"].contains(&ip),
            "the coordinator listens on {addr}: other containers and hosts cannot reach it"
        );
    }
    let (http, grpc) = (port_of(&http), port_of(&grpc));
    let published = ports("coordinator");
    let container: BTreeSet<u16> = published.iter().map(|(_, c)| *c).collect();
    assert_eq!(
        container,
        BTreeSet::from([http, grpc]),
        "services.coordinator.ports must be its REST ({http}) and gRPC ({grpc}) ports"
    );
    for (host, port) in &published {
        // The README tells operators to open these very ports.
        let host_port = host.as_deref().and_then(|h| h.rsplit(':').next());
        assert_eq!(
            host_port,
            Some(port.to_string().as_str()),
            "services.coordinator publishes container port {port} as {host:?}"
        );
    }
    for name in ["worker", "trainer"] {
        let url = effective(
            name,
            "--coordinator",
            &format!("{}_COORDINATOR", name.to_uppercase()),
        );
        assert_eq!(
            url,
            format!("http://coordinator:{grpc}"),
            "services.{name} must dial the coordinator service's gRPC port by default"
        );
    }
}

#[test]
fn coordinator_keeps_its_data_dir_on_a_named_volume() {
    let data_dir = effective("coordinator", "--data-dir", "COORDINATOR_DATA_DIR");
    assert!(
        data_dir.starts_with('/'),
        "the coordinator's data dir {data_dir:?} must be absolute (the image's WORKDIR is not a volume)"
    );
    let declared = compose()
        .get("volumes")
        .and_then(Value::as_mapping)
        .expect("top-level volumes: are declared");
    let mounted = volumes("coordinator")
        .into_iter()
        .find(|(_, target)| target.trim_end_matches('/') == data_dir.trim_end_matches('/'))
        .unwrap_or_else(|| panic!("services.coordinator mounts no volume at {data_dir}"));
    let source = mounted
        .0
        .expect("the data volume is named, so it outlives the container");
    assert!(
        declared.contains_key(source.as_str()),
        "services.coordinator mounts `{source}`, which volumes: does not declare"
    );
    let cache = effective("trainer", "--cache-dir", "TRAINER_CACHE_DIR");
    assert!(
        volumes("trainer")
            .iter()
            .any(|(_, target)| target.trim_end_matches('/') == cache.trim_end_matches('/')),
        "services.trainer keeps its cache at {cache}, which is not a volume"
    );
}

#[test]
fn coordinator_health_check_fetches_metrics_with_a_tool_the_image_has() {
    let http = port_of(&effective(
        "coordinator",
        "--http-addr",
        "COORDINATOR_HTTP_ADDR",
    ));
    let test = strings(
        service("coordinator")
            .get("healthcheck")
            .and_then(|h| h.get("test")),
        "services.coordinator.healthcheck.test",
    );
    assert_eq!(
        test.first().map(String::as_str),
        Some("CMD"),
        "the health check runs a command in exec form: {test:?}"
    );
    assert!(
        test.iter().any(|a| a.contains(&format!(":{http}/metrics"))),
        "the health check must fetch /metrics on the REST port {http}: {test:?}"
    );
    let tool = &test[1];
    let target = build_target("coordinator");
    let has_tool = dockerfile().apt_packages(&target).contains(tool)
        || dockerfile()
            .copied(&target)
            .iter()
            .any(|(_, s, _)| Path::new(s).file_name() == Some(tool.as_ref()));
    assert!(
        has_tool,
        "the health check runs `{tool}`, which stage `{target}` neither installs nor copies"
    );
    for name in ["worker", "trainer"] {
        let condition = service(name)
            .get("depends_on")
            .and_then(|d| d.get("coordinator"))
            .and_then(|c| c.get("condition"))
            .and_then(Value::as_str);
        assert_eq!(
            condition,
            Some("service_healthy"),
            "services.{name} must wait for a healthy coordinator"
        );
    }
}

#[test]
fn workers_scale_to_any_number_of_containers() {
    let worker = service("worker");
    for key in ["container_name", "hostname", "ports", "mac_address"] {
        assert!(
            !worker.contains_key(key),
            "services.worker sets `{key}`: `docker compose up --scale worker=40` would collide"
        );
    }
    for (flag, env, why) in [
        (
            "--threads",
            "WORKER_THREADS",
            "threads default to the container's cores",
        ),
        (
            "--host",
            "WORKER_HOST",
            "every replica would report one name",
        ),
    ] {
        assert_eq!(
            setting("worker", flag, env),
            None,
            "services.worker sets {flag}/{env}: {why}"
        );
    }
    for (source, target) in volumes("worker") {
        assert!(
            source.is_none(),
            "services.worker mounts {source:?} at {target}: replicas would share it"
        );
    }
}

#[test]
fn trainer_reserves_an_nvidia_gpu_and_runs_a_wgpu_build() {
    let devices = service("trainer")
        .get("deploy")
        .and_then(|d| d.get("resources"))
        .and_then(|r| r.get("reservations"))
        .and_then(|r| r.get("devices"))
        .and_then(Value::as_sequence)
        .expect("services.trainer.deploy.resources.reservations.devices");
    assert!(
        devices.iter().any(|d| {
            d.get("driver").and_then(Value::as_str) == Some("nvidia")
                && strings(d.get("capabilities"), "capabilities").contains(&"gpu".to_owned())
        }),
        "services.trainer reserves no device with driver nvidia and capabilities [gpu]"
    );
    assert_eq!(
        effective("trainer", "--backend", "TRAINER_BACKEND"),
        "wgpu",
        "the GPU trainer must train with --backend wgpu"
    );
    let features = build_args("trainer")
        .get("TRAINER_FEATURES")
        .cloned()
        .unwrap_or_default();
    assert!(
        features.split([',', ' ']).any(|f| f == "wgpu"),
        "services.trainer must build with TRAINER_FEATURES=wgpu, not {features:?}"
    );
    let file = dockerfile();
    let target = build_target("trainer");
    let (from, _, _) = file
        .copied(&target)
        .into_iter()
        .find(|(_, s, _)| s.ends_with("/trainer"))
        .expect("the trainer image copies the trainer");
    assert!(
        file.runs(&file.chain(&from))
            .iter()
            .any(|r| r.contains("cargo build")
                && r.contains("--features trainer/${TRAINER_FEATURES}")),
        "stage `{from}` must pass TRAINER_FEATURES to cargo build as --features trainer/…"
    );
    assert!(
        file.apt_packages(&target).contains("libvulkan1"),
        "stage `{target}` needs the Vulkan loader (libvulkan1) for wgpu"
    );
    // From the service's environment, else from the image's ENV.
    let capabilities = environment("trainer")
        .get("NVIDIA_DRIVER_CAPABILITIES")
        .cloned()
        .or_else(|| {
            file.chain(&target)
                .iter()
                .flat_map(|s| s.instructions.iter())
                .filter(|(k, _)| k == "ENV")
                .find_map(|(_, a)| a.strip_prefix("NVIDIA_DRIVER_CAPABILITIES="))
                .map(str::to_owned)
        })
        .unwrap_or_default();
    assert!(
        capabilities == "all" || capabilities.split(',').any(|c| c == "graphics"),
        "services.trainer needs NVIDIA_DRIVER_CAPABILITIES with graphics (Vulkan), not {capabilities:?}"
    );
}

#[test]
fn the_token_secret_reaches_all_three_services() {
    let secrets = compose()
        .get("secrets")
        .and_then(Value::as_mapping)
        .expect("top-level secrets: holds the fleet token");
    assert_eq!(secrets.len(), 1, "one shared token: {secrets:?}");
    let (name, secret) = secrets.iter().next().expect("one secret");
    let name = string(name, "secrets");
    let file = string(
        secret.get("file").expect("the token secret is a file"),
        "secrets.file",
    );
    let relative = PathBuf::from(file.trim_start_matches("./"));
    assert!(
        relative.is_relative() && relative.starts_with("deploy"),
        "the token file {file} lies under deploy/"
    );
    let ignored_by_git = read("deploy/.gitignore").lines().any(|l| {
        let l = l.trim().trim_start_matches('/');
        Some(l) == relative.file_name().and_then(|f| f.to_str())
    });
    assert!(
        ignored_by_git,
        "deploy/.gitignore must keep {file} out of git"
    );
    assert!(
        read(".dockerignore")
            .lines()
            .any(|l| Path::new(l.trim()) == relative),
        ".dockerignore must keep {file} out of every image's build context"
    );
    for service_name in SERVICES {
        let mounts = secret_mounts(service_name);
        let mount = mounts.get(&name).unwrap_or_else(|| {
            panic!("services.{service_name} does not mount the `{name}` secret")
        });
        let env = format!("{}_TOKEN_FILE", binary(service_name).to_uppercase());
        assert_eq!(
            setting(service_name, "--token-file", &env).as_ref(),
            Some(mount),
            "services.{service_name} must read its token from {mount} (--token-file or {env})"
        );
    }
    assert_eq!(
        setting("coordinator", "--token", "COORDINATOR_TOKEN"),
        None,
        "the coordinator's token comes from the secret, not from its command or environment"
    );
}

#[test]
fn compose_interpolation_takes_the_defaults() {
    assert_eq!(
        interpolate("${COORDINATOR_URL:-http://coordinator:50051}"),
        "http://coordinator:50051"
    );
    assert_eq!(interpolate("a${X-b}c$Y/$$"), "abc/$");
}
