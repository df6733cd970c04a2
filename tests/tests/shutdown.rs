//! SIGINT and SIGTERM stop `standalone` (coordinator, worker and trainer in one
//! process) promptly, in generation and in training, and a restart on the same data directory
//! picks the run up with nothing lost; a trainer whose coordinator is gone stops too.

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;
use system_tests::{Coordinator, Process, binaries, temp_dir, wait_until};

/// Far above the few seconds a stop takes, far below a hang; what matters is that it ends.
const STOP_WITHIN: Duration = Duration::from_secs(30);
const GENERATION: Duration = Duration::from_secs(600);

struct Standalone {
    process: Process,
    http: String,
    token: String,
}

impl Standalone {
    fn start(data_dir: &Path) -> Self {
        let mut child = Command::new(&binaries().standalone)
            .args(["--preset", "demo", "--worker-threads", "1"])
            .arg("--data-dir")
            .arg(data_dir)
            .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
            .env_remove("COORDINATOR_TOKEN")
            .env_remove("COORDINATOR_TOKEN_FILE")
            .env("RUST_LOG", "error")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("standalone starts");
        let stdout = child.stdout.take().expect("stdout is piped");
        let (url, found) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(u) = line.strip_prefix("dashboard: ") {
                    let _ = url.send(u.to_owned());
                }
            }
        });
        let url = found
            .recv_timeout(Duration::from_secs(60))
            .expect("standalone prints its dashboard URL");
        let (http, token) = url
            .split_once("/#token=")
            .expect("the URL carries the token");
        let saved = std::fs::read_to_string(data_dir.join("standalone.token")).unwrap();
        assert_eq!(
            saved.trim(),
            token,
            "the printed token is the one in the data dir"
        );
        Self {
            process: Process(child),
            http: http.to_owned(),
            token: token.to_owned(),
        }
    }

    fn get(&self, path: &str) -> Value {
        let body = ureq::get(&format!("{}{path}", self.http))
            .header("Authorization", &format!("Bearer {}", self.token))
            .call()
            .expect("the coordinator answers")
            .into_body()
            .read_to_string()
            .unwrap();
        serde_json::from_str(&body).unwrap()
    }

    /// Done trajectories of both datasets.
    fn done(&self) -> u64 {
        self.get("/api/v1/datasets")
            .as_array()
            .unwrap()
            .iter()
            .map(|d| {
                d["progress"]["done"].as_u64().unwrap() + d["progress"]["failed"].as_u64().unwrap()
            })
            .sum()
    }

    /// Sends `signal` and requires a clean exit within [`STOP_WITHIN`].
    fn stop(mut self, signal: &str) {
        let pid = self.process.0.id().to_string();
        assert!(
            Command::new("kill")
                .args([signal, &pid])
                .status()
                .unwrap()
                .success()
        );
        let start = std::time::Instant::now();
        loop {
            if let Some(status) = self.process.0.try_wait().unwrap() {
                assert!(status.success(), "{signal}: exit status {status}");
                return;
            }
            assert!(
                start.elapsed() < STOP_WITHIN,
                "still running {STOP_WITHIN:?} after {signal}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[test]
fn standalone_stops_on_sigint_and_sigterm_and_resumes_its_run() {
    let dir = temp_dir();
    let data = dir.path().join("data");

    // Mid-generation: ctrl-c.
    let run = Standalone::start(&data);
    wait_until(GENERATION, "the first trajectories", || run.done() >= 5);
    let datasets = run.get("/api/v1/datasets");
    run.stop("-INT");

    // The restart resumes the same datasets and sweep, with every result kept.
    let run = Standalone::start(&data);
    let again = run.get("/api/v1/datasets");
    let ids = |list: &Value| -> Vec<Value> {
        list.as_array()
            .unwrap()
            .iter()
            .map(|d| d["id"].clone())
            .collect()
    };
    assert_eq!(ids(&again), ids(&datasets), "no second run was submitted");
    let kept = run.done();
    assert!(kept >= 5, "{again}");

    // Mid-training: SIGTERM.
    wait_until(GENERATION, "a cell in training", || {
        run.get("/api/v1/sweeps")[0]["cells"]["running"]
            .as_u64()
            .is_some_and(|n| n > 0)
    });
    let trained_before = run.get("/api/v1/sweeps")[0]["cells"]["done"].clone();
    let generated = run.done();
    run.stop("-TERM");

    // The other dataset may still be generating while a cell trains, so results can land
    // between the count and the signal: nothing counted may be lost.
    let run = Standalone::start(&data);
    let resumed = run.done();
    assert!(
        resumed >= generated,
        "the datasets kept their results: {resumed} done after the restart, {generated} before"
    );
    assert_eq!(run.get("/api/v1/sweeps").as_array().unwrap().len(), 1);
    assert!(
        run.get("/api/v1/sweeps")[0]["cells"]["done"].as_u64() >= trained_before.as_u64(),
        "trained cells are kept"
    );
    run.stop("-TERM");
}

#[test]
fn a_trainer_whose_coordinator_is_gone_stops_on_sigterm() {
    let dir = temp_dir();
    let mut c = Coordinator::start(
        &dir.path().join("data"),
        Some("shutdown"),
        &system_tests::FAST_TIMINGS,
    );
    let id = c.create_dataset(&serde_json::json!({
        "objective": "qoc", "trajectories": 60, "nodes": 10, "seed": 3, "job_size": 4
    }));
    let _worker = c.spawn_worker(2);
    wait_until(GENERATION, "the dataset", || {
        c.progress(id)["state"] == "completed"
    });
    // Long enough to be mid-training whenever the coordinator goes.
    c.create_sweep(&serde_json::json!({
        "name": "long", "datasets": [id],
        "grid": {"units": [256], "layers": [4], "activations": ["softplus"]},
        "training": {"max_epochs": 10000, "early_stopping_patience": 1000},
    }));
    let mut trainer = c.spawn_trainer(&dir.path().join("cache"));
    wait_until(GENERATION, "an epoch", || {
        c.get("/api/v1/sweeps")[0]["cells"]["running"]
            .as_u64()
            .is_some_and(|n| n > 0)
    });
    c.process.kill9();
    assert!(
        trainer.terminate(STOP_WITHIN),
        "the trainer kept running after SIGTERM without its coordinator"
    );
}
