//! `GET /api/v1/events`: server-sent events carrying a compact progress snapshot of every
//! dataset and of the fleet, sent when it changes (checked every second) and at once on
//! connection.
//!
//! ```text
//! retry: 2000
//!
//! event: snapshot
//! data: {"at_ms":..,"datasets":[{"id":1,"state":"running","priority":0,"objective":"qoc","total":200,
//! data:   "done":57,"failed":0,"leased":16,"queued":127,"cancelled":0,"trajectories_per_second":9.5,
//! data:   "eta_seconds":15.1,"shards_sealed":1,"shards_total":4}],"workers":{"alive":1,..}}
//! ```
//! (each `data:` line is one whole JSON document; the wrapping above is for reading.)
//!
//! The route sits behind the same token rule as every read. Browsers' `EventSource` cannot
//! send an `Authorization` header, so the dashboard reads the stream with `fetch`.
//! A stream ends after [`STREAM_LIFETIME`] (clients reconnect, as SSE clients do) or on
//! SIGTERM / ctrl-c, so that an open dashboard never holds up a graceful shutdown.

use super::AppState;
use crate::Result;
use crate::dataset;
use crate::store::now_ms;
use axum::body::Body;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use serde::Serialize;
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio_util::io::ReaderStream;

pub fn router() -> utoipa_axum::router::OpenApiRouter<AppState> {
    utoipa_axum::router::OpenApiRouter::new().routes(utoipa_axum::routes!(events))
}

const TICK: Duration = Duration::from_secs(1);
/// An unchanged stream still sends a comment this often, so proxies and the client can
/// tell a quiet coordinator from a dead connection (and a gone client is noticed).
const KEEP_ALIVE: Duration = Duration::from_secs(5);
pub const STREAM_LIFETIME: Duration = Duration::from_secs(60);

#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct DatasetSnapshot {
    pub id: i64,
    pub state: String,
    /// Queue priority: higher first.
    pub priority: i64,
    /// The dataset's problem, e.g. `quadcopter`, `cartpole`.
    pub problem: String,
    pub objective: String,
    pub total: i64,
    pub done: i64,
    pub failed: i64,
    pub leased: i64,
    pub queued: i64,
    pub cancelled: i64,
    pub trajectories_per_second: f64,
    pub eta_seconds: Option<f64>,
    pub shards_sealed: i64,
    pub shards_total: i64,
}

#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct FleetSnapshot {
    pub alive: i64,
    pub lost: i64,
    pub left: i64,
    /// Solver threads of the alive workers.
    pub threads: i64,
}

#[derive(Debug, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Snapshot {
    pub at_ms: i64,
    pub datasets: Vec<DatasetSnapshot>,
    pub workers: FleetSnapshot,
    /// The data directory's free space; `short` while results are refused for want of it.
    pub storage: crate::storage::StorageView,
}

pub async fn snapshot(c: &crate::Coordinator) -> Result<Snapshot> {
    let datasets = dataset::list(&c.db)
        .await?
        .into_iter()
        .map(|v| DatasetSnapshot {
            id: v.id,
            state: v.state,
            priority: v.priority,
            problem: v.problem,
            objective: v.spec.objective.to_string(),
            total: v.progress.total,
            done: v.progress.done,
            failed: v.progress.failed,
            leased: v.progress.leased,
            queued: v.progress.queued,
            cancelled: v.progress.cancelled,
            trajectories_per_second: v.progress.trajectories_per_second,
            eta_seconds: v.progress.eta_seconds,
            shards_sealed: v.progress.shards_sealed,
            shards_total: v.progress.shards_total,
        })
        .collect();
    let by_state = crate::lease::WORKERS.census(&c.db).await?;
    let count = |s: &str| by_state.iter().find(|(k, ..)| k == s);
    Ok(Snapshot {
        at_ms: now_ms(),
        datasets,
        workers: FleetSnapshot {
            alive: count("alive").map_or(0, |r| r.1),
            lost: count("lost").map_or(0, |r| r.1),
            left: count("left").map_or(0, |r| r.1),
            threads: count("alive").map_or(0, |r| r.2),
        },
        storage: c.storage.view(),
    })
}

/// Whether two snapshots differ in anything but their time stamp and the free space, which
/// moves with every write (an outage's start and end, and its refusals, do count).
fn changed(a: &Snapshot, b: &Snapshot) -> bool {
    let outage = |s: &Snapshot| (s.storage.short, s.storage.results_refused);
    a.datasets != b.datasets || a.workers != b.workers || outage(a) != outage(b)
}

fn event(s: &Snapshot) -> String {
    let json = serde_json::to_string(s).expect("a snapshot always serialises");
    format!("event: snapshot\ndata: {json}\n\n")
}

/// Server-sent events: a `snapshot` event (data: a [`Snapshot`] as JSON) at once and
/// whenever the progress of a dataset or of the fleet changes; a stream ends after a minute
/// and clients reconnect.
#[utoipa::path(
    get,
    path = "/",
    tag = "events",
    responses((status = 200, description = "`text/event-stream` of `snapshot` events, each data line a Snapshot", content_type = "text/event-stream", body = Snapshot))
)]
async fn events(State(c): State<AppState>) -> Result<impl IntoResponse> {
    // Fail the request itself (with the API's JSON error) if the first snapshot fails.
    let first = snapshot(&c).await?;
    let (mut tx, rx) = tokio::io::duplex(64 * 1024);
    tokio::spawn(async move {
        let stop = tokio::time::sleep(STREAM_LIFETIME);
        tokio::pin!(stop);
        // tokio delivers a signal to every listener, so this one runs beside the command
        // line's own handler without taking it over.
        let shutdown = fleet_proto::shutdown_signal();
        tokio::pin!(shutdown);
        let mut sent = first;
        let mut quiet_since = tokio::time::Instant::now();
        if tx
            .write_all(format!("retry: 2000\n\n{}", event(&sent)).as_bytes())
            .await
            .is_err()
        {
            return;
        }
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await;
        loop {
            tokio::select! {
                _ = &mut stop => break,
                _ = &mut shutdown => break,
                _ = tick.tick() => {}
            }
            let text = match snapshot(&c).await {
                Ok(now) if changed(&now, &sent) => {
                    let text = event(&now);
                    sent = now;
                    text
                }
                Ok(_) if quiet_since.elapsed() >= KEEP_ALIVE => ": keep-alive\n\n".to_owned(),
                Ok(_) => continue,
                Err(e) => {
                    tracing::warn!(error = %e, "progress snapshot failed; the event stream ends");
                    break;
                }
            };
            // A write fails once the client has gone and the body was dropped.
            if tx.write_all(text.as_bytes()).await.is_err() {
                return;
            }
            quiet_since = tokio::time::Instant::now();
        }
        let _ = tx.shutdown().await;
    });
    Ok((
        [
            (header::CONTENT_TYPE, "text/event-stream"),
            (header::CACHE_CONTROL, "no-cache"),
            // nginx and similar proxies would otherwise buffer the stream.
            (header::HeaderName::from_static("x-accel-buffering"), "no"),
        ],
        Body::from_stream(ReaderStream::new(rx)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Config;
    use tokio::io::AsyncBufReadExt;

    fn config(dir: &std::path::Path) -> Config {
        Config {
            data_dir: dir.to_owned(),
            http_addr: "127.0.0.1:0".parse().unwrap(),
            grpc_addr: "127.0.0.1:0".parse().unwrap(),
            token: None,
            auth_reads: false,
            lease_timeout: Duration::from_secs(60),
            worker_timeout: Duration::from_secs(10),
            poll_interval: Duration::from_secs(1),
            max_attempts: 3,
            max_trajectories: 1000,
            reserve_bytes: 0,
        }
    }

    /// Reads `data:` lines of snapshot events from a raw HTTP/1.1 response.
    async fn next_snapshot(
        lines: &mut tokio::io::Lines<tokio::io::BufReader<tokio::net::TcpStream>>,
    ) -> serde_json::Value {
        loop {
            let line = lines.next_line().await.unwrap().expect("stream open");
            // Chunked transfer encoding puts size lines between chunks; data lines are whole.
            if let Some(json) = line.strip_prefix("data: ") {
                return serde_json::from_str(json).unwrap();
            }
        }
    }

    #[tokio::test]
    async fn a_new_dataset_is_pushed_without_asking() {
        let dir = tempfile::tempdir().unwrap();
        let c = crate::Coordinator::open(config(dir.path())).await.unwrap();
        let app = crate::api::router(c.clone());
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move { axum::serve(listener, app).await });

        let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
        stream
            .write_all(b"GET /api/v1/events HTTP/1.1\r\nhost: 127.0.0.1\r\n\r\n")
            .await
            .unwrap();
        let mut lines = tokio::io::BufReader::new(stream).lines();
        let head = lines.next_line().await.unwrap().unwrap();
        assert!(head.contains("200"), "{head}");
        let first = next_snapshot(&mut lines).await;
        assert_eq!(first["datasets"], serde_json::json!([]));

        let spec = crate::spec::Body::<crate::spec::DatasetSpec>::parse(
            br#"{"objective":"toc","trajectories":10,"nodes":5,"seed":1}"#,
            &1000,
        )
        .unwrap()
        .spec;
        let id = dataset::create(&c.db, &spec).await.unwrap();
        let pushed = tokio::time::timeout(Duration::from_secs(5), next_snapshot(&mut lines))
            .await
            .expect("a snapshot within a few ticks");
        let d = &pushed["datasets"][0];
        assert_eq!(d["id"], id);
        assert_eq!(d["objective"], "toc");
        assert_eq!(
            (d["total"].as_i64(), d["queued"].as_i64()),
            (Some(10), Some(10))
        );
        assert_eq!(pushed["workers"]["alive"], 0);
    }
}
