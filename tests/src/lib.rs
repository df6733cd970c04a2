//! Harness for the system tests: builds and spawns the real `coordinator`, `worker`,
//! `trainer` and `standalone` binaries on loopback with ephemeral ports and temporary data
//! directories, and talks to them over REST and gRPC like any client would.

use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;
use std::collections::VecDeque;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock, mpsc};
use std::time::{Duration, Instant};

pub mod faults;

/// Paths of the freshly built binaries, built once per test process.
pub struct Binaries {
    pub coordinator: PathBuf,
    pub worker: PathBuf,
    pub trainer: PathBuf,
    pub standalone: PathBuf,
}

/// `cargo test` builds other packages' binaries only for their own integration tests, so
/// the harness asks cargo itself (a no-op when up to date), in the profile the tests were
/// built with and honouring `CARGO_TARGET_DIR`, and takes the paths from its JSON output.
pub fn binaries() -> &'static Binaries {
    static BINARIES: OnceLock<Binaries> = OnceLock::new();
    BINARIES.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned());
        let workspace = Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("tests/ lies in the workspace");
        let release = std::env::current_exe()
            .ok()
            .and_then(|p| {
                p.parent()
                    .and_then(Path::parent)
                    .map(|d| d.ends_with("release"))
            })
            .unwrap_or(false);
        let mut command = Command::new(cargo);
        command
            .current_dir(workspace)
            .args([
                "build",
                "-p",
                "coordinator",
                "-p",
                "worker",
                "-p",
                "trainer",
                "-p",
                "standalone",
                "--bins",
                "--message-format=json-render-diagnostics",
            ])
            .stderr(Stdio::inherit());
        if release {
            command.arg("--release");
        }
        let output = command.output().expect("cargo runs");
        assert!(
            output.status.success(),
            "building the coordinator, worker, trainer and standalone binaries failed"
        );
        let mut found = (None, None, None, None);
        for line in String::from_utf8_lossy(&output.stdout).lines() {
            let Ok(message) = serde_json::from_str::<Value>(line) else {
                continue;
            };
            let (Some(name), Some(exe)) = (
                message.pointer("/target/name").and_then(Value::as_str),
                message.get("executable").and_then(Value::as_str),
            ) else {
                continue;
            };
            match name {
                "coordinator" => found.0 = Some(PathBuf::from(exe)),
                "worker" => found.1 = Some(PathBuf::from(exe)),
                "trainer" => found.2 = Some(PathBuf::from(exe)),
                "standalone" => found.3 = Some(PathBuf::from(exe)),
                _ => {}
            }
        }
        Binaries {
            coordinator: found.0.expect("cargo reported the coordinator executable"),
            worker: found.1.expect("cargo reported the worker executable"),
            trainer: found.2.expect("cargo reported the trainer executable"),
            standalone: found.3.expect("cargo reported the standalone executable"),
        }
    })
}

/// Polls `condition` every 50 ms until it holds; panics with `what` after `timeout`.
pub fn wait_until(timeout: Duration, what: &str, mut condition: impl FnMut() -> bool) {
    let start = Instant::now();
    while !condition() {
        assert!(
            start.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A child process killed when dropped, so a failing test leaves nothing running.
pub struct Process(pub Child);

impl Process {
    /// SIGKILL, the crash the fleet has to survive.
    pub fn kill9(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }

    /// SIGTERM, the polite stop; returns whether it exited successfully in time.
    pub fn terminate(&mut self, timeout: Duration) -> bool {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.0.id().to_string())
            .status();
        let start = Instant::now();
        while start.elapsed() < timeout {
            if let Ok(Some(status)) = self.0.try_wait() {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.0.try_wait(), Ok(None))
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill9();
    }
}

pub struct Coordinator {
    pub process: Process,
    pub http: String,
    pub grpc: String,
    pub data_dir: PathBuf,
    pub token: Option<String>,
    log: Arc<Mutex<VecDeque<String>>>,
    extra: Vec<String>,
    /// Where it runs: a network namespace (`ip netns exec`), the address it listens on, and
    /// the host the test reaches it by.
    place: Place,
}

/// Where a coordinator runs and is reached: loopback by default.
#[derive(Debug, Clone)]
pub struct Place {
    pub netns: Option<String>,
    pub bind: String,
    pub reach: String,
}

impl Default for Place {
    fn default() -> Self {
        Self {
            netns: None,
            bind: "127.0.0.1".into(),
            reach: "127.0.0.1".into(),
        }
    }
}

/// Lease and liveness timings short enough for tests to see expiries in seconds.
pub const FAST_TIMINGS: [&str; 6] = [
    "--poll-interval-ms",
    "200",
    "--worker-timeout-s",
    "2",
    "--lease-timeout-s",
    "30",
];

impl Coordinator {
    /// Starts `coordinator serve` on loopback ports the kernel picks (port 0, read back from
    /// its log, so parallel tests never race for a "free" port) and waits until it listens.
    pub fn start(data_dir: &Path, token: Option<&str>, extra: &[&str]) -> Self {
        Self::start_at(Place::default(), data_dir, token, extra)
    }

    /// [`Coordinator::start`] at a [`Place`]: in a network namespace, listening on `bind`.
    pub fn start_at(place: Place, data_dir: &Path, token: Option<&str>, extra: &[&str]) -> Self {
        let mut c = Self {
            process: Process(Command::new("true").spawn().expect("true runs")),
            http: String::new(),
            grpc: String::new(),
            data_dir: data_dir.to_owned(),
            token: token.map(str::to_owned),
            log: Arc::default(),
            extra: extra.iter().map(|s| s.to_string()).collect(),
            place,
        };
        c.restart();
        c
    }

    /// [`Coordinator::start`] from async code, off the runtime's threads (it waits).
    pub async fn start_async(data_dir: &Path, token: Option<&str>, extra: &[&str]) -> Self {
        let data_dir = data_dir.to_owned();
        let token = token.map(str::to_owned);
        let extra: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        tokio::task::spawn_blocking(move || {
            let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
            Self::start(&data_dir, token.as_deref(), &extra)
        })
        .await
        .expect("the coordinator starts")
    }

    /// A fleet (solver worker) gRPC client on a fresh connection, with this bearer token.
    pub async fn fleet_client(&self, token: Option<&str>) -> fleet_proto::FleetClient {
        let channel = tonic::transport::Endpoint::from_shared(self.grpc.clone())
            .expect("a valid gRPC address")
            .connect()
            .await
            .expect("the coordinator's gRPC port answers");
        fleet_proto::client(channel, fleet_proto::BearerToken::new(token).unwrap())
    }

    /// (Re)starts the process on the same ports and data directory; a running one is killed
    /// first (SIGKILL), so the new one finds its ports free.
    pub fn restart(&mut self) {
        self.process.kill9();
        // The ports of the first start; before it (empty URLs) the kernel picks them.
        let bind = &self.place.bind;
        let address = |url: &str| {
            let port = url.rsplit_once(':').map_or("0", |(_, port)| port);
            format!("{bind}:{port}")
        };
        let (http, grpc) = (address(&self.http), address(&self.grpc));
        let mut command = match &self.place.netns {
            Some(netns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", netns])
                    .arg(&binaries().coordinator);
                c
            }
            None => Command::new(&binaries().coordinator),
        };
        command
            .arg("serve")
            .arg("--data-dir")
            .arg(&self.data_dir)
            .arg("--http-addr")
            .arg(&http)
            .arg("--grpc-addr")
            .arg(&grpc)
            .args(&self.extra)
            .env_remove("COORDINATOR_TOKEN")
            .env_remove("COORDINATOR_TOKEN_FILE")
            .env("RUST_LOG", "warn,coordinator=info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if let Some(token) = &self.token {
            command.env("COORDINATOR_TOKEN", token);
        }
        let mut child = command.spawn().expect("the coordinator starts");
        let stderr = child.stderr.take().expect("stderr is piped");
        self.process = Process(child);
        let (listening, addresses) = mpsc::channel();
        let log = self.log.clone();
        // Drains the pipe for the process's whole life (a full pipe would block its logging)
        // and keeps the tail for failure messages.
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                if let Some(found) = listening_addresses(&line) {
                    let _ = listening.send(found);
                }
                let mut log = log.lock().unwrap();
                if log.len() == 200 {
                    log.pop_front();
                }
                log.push_back(line);
            }
        });
        match addresses.recv_timeout(Duration::from_secs(60)) {
            Ok((http, grpc)) => {
                let reach = |addr: &str| {
                    let port = addr.rsplit_once(':').map_or("", |(_, port)| port);
                    format!("http://{}:{port}", self.place.reach)
                };
                self.http = reach(&http);
                self.grpc = reach(&grpc);
            }
            Err(e) => {
                let status = self.process.0.try_wait();
                panic!(
                    "the coordinator did not start listening ({e}; exit status {status:?}):\n{}",
                    self.log_tail()
                );
            }
        }
    }

    /// The last lines the coordinator logged (warnings, errors and its own info lines).
    pub fn log_tail(&self) -> String {
        let log = self.log.lock().unwrap();
        log.iter()
            .map(String::as_str)
            .collect::<Vec<_>>()
            .join("\n")
    }

    pub fn process_alive(&mut self) -> bool {
        self.process.is_running()
    }

    /// Writes the token to a file for workers' `--token-file`.
    pub fn token_file(&self) -> Option<PathBuf> {
        self.token.as_ref().map(|t| {
            let path = self.data_dir.with_extension("token");
            std::fs::write(&path, t).expect("token file is writable");
            path
        })
    }

    /// `(status, JSON body)` of a request; `token` None sends no Authorization header.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        body: Option<&str>,
        token: Option<&str>,
    ) -> (u16, Value) {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .build()
            .into();
        let url = format!("{}{path}", self.http);
        let auth = token.map(|t| format!("Bearer {t}"));
        let response = match method {
            "GET" => {
                let mut r = agent.get(&url);
                if let Some(a) = &auth {
                    r = r.header("Authorization", a);
                }
                r.call()
            }
            "POST" => {
                let mut r = agent.post(&url).header("Content-Type", "application/json");
                if let Some(a) = &auth {
                    r = r.header("Authorization", a);
                }
                r.send(body.unwrap_or(""))
            }
            other => panic!("unsupported method {other}"),
        }
        .expect("the coordinator answers");
        let status = response.status().as_u16();
        let text = response.into_body().read_to_string().unwrap_or_default();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    pub fn get(&self, path: &str) -> Value {
        let (status, body) = self.request("GET", path, None, self.token.as_deref());
        assert_eq!(status, 200, "GET {path}: {body}");
        body
    }

    /// Creates a dataset; returns its id.
    pub fn create_dataset(&self, spec: &Value) -> i64 {
        let (status, body) = self.request(
            "POST",
            "/api/v1/datasets",
            Some(&spec.to_string()),
            self.token.as_deref(),
        );
        assert_eq!(status, 201, "creating {spec}: {body}");
        body["id"].as_i64().expect("the id is a number")
    }

    /// Creates a sweep; returns its id.
    pub fn create_sweep(&self, spec: &Value) -> i64 {
        let (status, body) = self.request(
            "POST",
            "/api/v1/sweeps",
            Some(&spec.to_string()),
            self.token.as_deref(),
        );
        assert_eq!(status, 201, "creating {spec}: {body}");
        body["id"].as_i64().expect("the id is a number")
    }

    pub fn progress(&self, id: i64) -> Value {
        self.get(&format!("/api/v1/datasets/{id}"))
    }

    /// Downloads a shard file to `dir`; returns its path.
    pub fn download(&self, url_path: &str, dir: &Path) -> PathBuf {
        let mut r = ureq::get(&format!("{}{url_path}", self.http));
        if let Some(t) = &self.token {
            r = r.header("Authorization", &format!("Bearer {t}"));
        }
        let bytes = r
            .call()
            .expect("the shard downloads")
            .into_body()
            .with_config()
            .limit(1 << 30)
            .read_to_vec()
            .expect("the shard body reads");
        let path = dir.join(url_path.trim_start_matches('/').replace('/', "_"));
        std::fs::write(&path, bytes).expect("the download is writable");
        path
    }

    pub fn spawn_worker(&self, threads: usize) -> Process {
        self.worker(Command::new(&binaries().worker), &self.grpc, threads)
    }

    /// A worker that keeps the models it warm-starts from in `cache`.
    pub fn spawn_worker_caching(&self, threads: usize, cache: &Path) -> Process {
        let mut command = Command::new(&binaries().worker);
        command.arg("--model-cache").arg(cache);
        self.worker(command, &self.grpc, threads)
    }

    /// A worker in network namespace `netns` that reaches the coordinator's gRPC port at
    /// `host`, named `name` (its host name in the fleet views).
    pub fn spawn_worker_in(&self, netns: &str, host: &str, name: &str, threads: usize) -> Process {
        let port = self.grpc.rsplit_once(':').map_or("", |(_, port)| port);
        let mut command = Command::new("ip");
        command
            .args(["netns", "exec", netns])
            .arg(&binaries().worker)
            .args(["--host", name]);
        self.worker(command, &format!("http://{host}:{port}"), threads)
    }

    /// Starts `command` (the worker binary, maybe behind a prefix) talking to `coordinator`.
    fn worker(&self, mut command: Command, coordinator: &str, threads: usize) -> Process {
        command
            .arg("--coordinator")
            .arg(coordinator)
            .arg("--threads")
            .arg(threads.to_string())
            .env("RUST_LOG", "error")
            .stdout(Stdio::null());
        if let Some(path) = self.token_file() {
            command.arg("--token-file").arg(path);
        }
        Process(command.spawn().expect("the worker starts"))
    }

    /// The value of one sample of `/metrics` (`name` with its labels), if it is there.
    pub fn metric(&self, name: &str) -> Option<f64> {
        let text = self
            .request("GET", "/metrics", None, self.token.as_deref())
            .1;
        let text = text.as_str()?.to_owned();
        text.lines()
            .find_map(|line| line.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
    }

    /// The first `snapshot` of the dashboard's event stream (`GET /api/v1/events`).
    pub fn first_snapshot(&self) -> Value {
        let mut r = ureq::get(&format!("{}/api/v1/events", self.http));
        if let Some(t) = &self.token {
            r = r.header("Authorization", &format!("Bearer {t}"));
        }
        let body = r.call().expect("the event stream opens").into_body();
        let reader = std::io::BufReader::new(body.into_reader());
        for line in reader.lines() {
            let line = line.expect("the event stream reads");
            if let Some(data) = line.strip_prefix("data: ") {
                return serde_json::from_str(data).expect("a snapshot is JSON");
            }
        }
        panic!("the event stream ended before a snapshot")
    }

    /// One SQL query's rows on the coordinator's database, read-only, through the `sqlite3`
    /// shell (WAL lets it read beside the running coordinator), `|`-separated.
    pub fn sql(&self, query: &str) -> String {
        faults::sqlite(&self.data_dir.join("coordinator.db"), query)
    }
}

/// The jobs a worker's poll is handed (at most `max_jobs`), failing the test on any error.
pub async fn lease_jobs(
    client: &mut fleet_proto::FleetClient,
    worker_id: u64,
    max_jobs: u32,
) -> Vec<fleet_proto::v1::Job> {
    client
        .lease(fleet_proto::v1::LeaseRequest {
            worker_id,
            max_jobs,
        })
        .await
        .expect("the lease is granted")
        .into_inner()
        .jobs
}

/// Genuine results for a job, each trajectory solved as the worker solves it (the coordinator
/// validates every converged grid against the job, so made-up ones are refused).
pub fn solve_job(job: &fleet_proto::v1::Job) -> Vec<fleet_proto::v1::TrajectoryResult> {
    let (posed, trajectories) = worker::fleet::resolve(job).expect("the job names its problem");
    trajectories
        .iter()
        .map(|t| worker::fleet::to_result(t.id, &worker::fleet::solve(&posed, &t.x0, &t.goal)))
        .collect()
}

/// `(http, grpc)` from the coordinator's "coordinator listening http=… grpc=…" log line.
fn listening_addresses(line: &str) -> Option<(String, String)> {
    let rest = &line[line.find("coordinator listening ")? + "coordinator listening ".len()..];
    let field = |name: &str| {
        rest.split_whitespace()
            .find_map(|kv| kv.strip_prefix(name))
            .map(str::to_owned)
    };
    Some((field("http=")?, field("grpc=")?))
}

impl Coordinator {
    /// A trainer in service mode on the CPU backend, caching shards under `cache_dir`.
    pub fn spawn_trainer(&self, cache_dir: &Path) -> Process {
        let mut command = Command::new(&binaries().trainer);
        command
            .arg("--coordinator")
            .arg(&self.grpc)
            .arg("--cache-dir")
            .arg(cache_dir)
            .env("RUST_LOG", "error")
            .stdout(Stdio::null());
        if let Some(path) = self.token_file() {
            command.arg("--token-file").arg(path);
        }
        Process(command.spawn().expect("the trainer starts"))
    }
}

/// All record batches of a Parquet file, and its schema as written.
pub fn read_parquet(path: &Path) -> (arrow_schema::SchemaRef, Vec<RecordBatch>) {
    let file = std::fs::File::open(path).expect("the shard opens");
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).expect("the shard is Parquet");
    let schema = builder.schema().clone();
    let batches = builder
        .build()
        .expect("the shard reads")
        .collect::<Result<Vec<_>, _>>()
        .expect("every batch decodes");
    (schema, batches)
}

pub fn temp_dir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("fleet-test-")
        .tempdir()
        .expect("a temp dir")
}

/// Column names and types of the two shard files, as docs/CONTRACTS.md declares them.
pub const POINTS_COLUMNS: [(&str, arrow_schema::DataType); 10] = {
    use arrow_schema::DataType::{Float64, Int32, Int64};
    [
        ("trajectory_id", Int64),
        ("point", Int32),
        ("t", Float64),
        ("x", Float64),
        ("vx", Float64),
        ("z", Float64),
        ("vz", Float64),
        ("theta", Float64),
        ("thrust", Float64),
        ("pitch_rate", Float64),
    ]
};

pub const TRAJECTORIES_COLUMNS: [(&str, arrow_schema::DataType); 12] = {
    use arrow_schema::DataType::{Float64, Int32, Int64, Utf8};
    [
        ("trajectory_id", Int64),
        ("x0_x", Float64),
        ("x0_vx", Float64),
        ("x0_z", Float64),
        ("x0_vz", Float64),
        ("x0_theta", Float64),
        ("status", Utf8),
        ("cost", Float64),
        ("final_time", Float64),
        ("iterations", Int32),
        ("attempts", Int32),
        ("solve_ms", Float64),
    ]
};

fn assert_schema(
    schema: &arrow_schema::Schema,
    expected: &[(&str, arrow_schema::DataType)],
    path: &Path,
) {
    let actual: Vec<(&str, &arrow_schema::DataType)> = schema
        .fields()
        .iter()
        .map(|f| (f.name().as_str(), f.data_type()))
        .collect();
    let expected: Vec<(&str, &arrow_schema::DataType)> =
        expected.iter().map(|(n, t)| (*n, t)).collect();
    assert_eq!(actual, expected, "schema of {}", path.display());
}

/// A shard column by name, as its declared array type; panics naming it otherwise.
pub fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str) -> &'a T {
    batch
        .column_by_name(name)
        .unwrap_or_else(|| panic!("column {name}"))
        .as_any()
        .downcast_ref::<T>()
        .unwrap_or_else(|| panic!("column {name} has the declared type"))
}

/// Checks a finished dataset end to end through the public API: every initial state of
/// the seed's sample appears in the shards exactly once, with the declared schema, and
/// every converged trajectory has its complete grid. Returns the number converged.
pub fn verify_dataset(
    c: &Coordinator,
    id: i64,
    seed: u64,
    trajectories: usize,
    nodes: usize,
) -> usize {
    use arrow_array::{Float64Array, Int32Array, Int64Array, StringArray};
    let view = c.progress(id);
    assert_eq!(view["state"], "completed", "{view}");
    let p = &view["progress"];
    assert_eq!(p["queued"], 0, "{view}");
    assert_eq!(p["leased"], 0, "{view}");
    let done = p["done"].as_u64().expect("done") as usize;
    assert_eq!(
        done + p["failed"].as_u64().expect("failed") as usize,
        trajectories,
        "{view}"
    );

    let expected_x0 = worker::state_space::StateSpace::paper().sample(seed, trajectories);
    let points = 2 * nodes - 1;
    let dir = temp_dir();
    let shards = c.get(&format!("/api/v1/datasets/{id}/shards"));
    let shards = shards.as_array().expect("a list of shards");
    assert_eq!(
        shards.len() as u64,
        p["shards_total"].as_u64().expect("shards_total")
    );
    let mut seen = vec![0u32; trajectories];
    let mut converged = Vec::new();
    for shard in shards {
        let path = c.download(shard["trajectories_url"].as_str().expect("url"), dir.path());
        let (schema, batches) = read_parquet(&path);
        assert_schema(&schema, &TRAJECTORIES_COLUMNS, &path);
        for batch in &batches {
            let ids = column::<Int64Array>(batch, "trajectory_id");
            let status = column::<StringArray>(batch, "status");
            let x0: Vec<&Float64Array> = ["x0_x", "x0_vx", "x0_z", "x0_vz", "x0_theta"]
                .iter()
                .map(|n| column::<Float64Array>(batch, n))
                .collect();
            for row in 0..batch.num_rows() {
                let tid = ids.value(row) as usize;
                assert!(tid < trajectories, "trajectory id {tid} out of range");
                seen[tid] += 1;
                let x: Vec<f64> = x0.iter().map(|c| c.value(row)).collect();
                assert_eq!(x, expected_x0[tid], "x0 of trajectory {tid}");
                if status.value(row) == "converged" {
                    converged.push(tid);
                }
            }
        }
        let path = c.download(shard["points_url"].as_str().expect("url"), dir.path());
        let (schema, batches) = read_parquet(&path);
        assert_schema(&schema, &POINTS_COLUMNS, &path);
        let mut rows: Vec<(usize, i32, [f64; 5])> = Vec::new();
        for batch in &batches {
            let ids = column::<Int64Array>(batch, "trajectory_id");
            let point = column::<Int32Array>(batch, "point");
            let x: Vec<&Float64Array> = ["x", "vx", "z", "vz", "theta"]
                .iter()
                .map(|n| column::<Float64Array>(batch, n))
                .collect();
            for row in 0..batch.num_rows() {
                let state = [0, 1, 2, 3, 4].map(|k| x[k].value(row));
                rows.push((ids.value(row) as usize, point.value(row), state));
            }
        }
        assert_eq!(
            shard["points_rows"].as_u64(),
            Some(rows.len() as u64),
            "points_rows of {}",
            path.display()
        );
        for grid in rows.chunks(points) {
            let tid = grid[0].0;
            assert!(
                converged.contains(&tid),
                "points for a trajectory not converged: {tid}"
            );
            for (j, (id, point, _)) in grid.iter().enumerate() {
                assert_eq!(
                    (*id, *point),
                    (tid, j as i32),
                    "grid of trajectory {tid} is ordered and complete"
                );
            }
            let start_error = grid[0]
                .2
                .iter()
                .zip(&expected_x0[tid])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                start_error < 1e-6,
                "trajectory {tid} starts {start_error} away from x0"
            );
        }
        assert_eq!(rows.len() % points, 0, "whole grids only");
    }
    assert!(
        seen.iter().all(|&n| n == 1),
        "every initial state exactly once"
    );
    assert_eq!(converged.len(), done);
    done
}
