//! Faults beyond kill -9, each survived with nothing lost and nothing duplicated: the data
//! directory's disk filling up, a worker host cut off by the network past its lease, and a
//! slow, lossy link. They need root (a tmpfs, network namespaces) and iproute2 and sqlite3,
//! which CI has (`.ci/run`); without them each says why and skips.

use serde_json::{Value, json};
use std::process::Command;
use std::time::{Duration, Instant};
use system_tests::faults::{self, Net, Tmpfs};
use system_tests::{Coordinator, Place, Process, temp_dir, verify_dataset, wait_until};

const SEED: u64 = 23;

/// Whether the test cannot run here; says why on stderr.
fn skipped(test: &str, programs: &[&str]) -> bool {
    match faults::missing(programs) {
        Some(why) => {
            eprintln!("SKIPPED {test}: {why}");
            true
        }
        None => false,
    }
}

fn spec(trajectories: usize, nodes: usize, shard_size: usize) -> Value {
    json!({
        "objective": "qoc", "trajectories": trajectories, "nodes": nodes, "seed": SEED,
        "shard_size": shard_size, "job_size": 4,
    })
}

fn metric(c: &Coordinator, name: &str) -> f64 {
    c.metric(name)
        .unwrap_or_else(|| panic!("/metrics has no {name}"))
}

/// Every worker's recorded trajectories together: each trajectory is credited once, to the
/// worker whose submission stored it.
fn credited(c: &Coordinator) -> u64 {
    c.get("/api/v1/workers")
        .as_array()
        .expect("a list of workers")
        .iter()
        .map(|w| w["trajectories_done"].as_u64().unwrap_or(0))
        .sum()
}

/// Waits for the dataset to complete, then checks every trajectory is in its shards exactly
/// once and credited to exactly one worker.
fn completed_exactly_once(
    c: &Coordinator,
    id: i64,
    (trajectories, nodes): (usize, usize),
    timeout: Duration,
) {
    wait_until(timeout, "the dataset to complete", || {
        c.progress(id)["state"] == "completed"
    });
    verify_dataset(c, id, SEED, trajectories, nodes);
    assert_eq!(
        credited(c),
        trajectories as u64,
        "each trajectory stored once"
    );
}

/// Every shard the API lists downloads and reads as whole Parquet files.
fn listed_shards_are_whole(c: &Coordinator, id: i64) -> usize {
    let dir = temp_dir();
    let shards = c.get(&format!("/api/v1/datasets/{id}/shards"));
    let shards = shards.as_array().expect("a list of shards");
    for shard in shards {
        for kind in ["points_url", "trajectories_url"] {
            let path = c.download(shard[kind].as_str().expect("a url"), dir.path());
            system_tests::read_parquet(&path);
        }
    }
    shards.len()
}

/// Nothing is recorded whose grid is not on disk: every converged result of a shard not yet
/// sealed points inside its fsynced staging file.
fn recorded_grids_are_staged(c: &Coordinator, id: i64, nodes: usize) {
    let record = ((2 * nodes - 1) * 8 * 8) as u64;
    let rows = c.sql(&format!(
        "SELECT s.idx, MAX(r.staging_offset) FROM results r JOIN shards s \
         ON s.dataset_id = r.dataset_id AND r.trajectory_id >= s.first_trajectory \
         AND r.trajectory_id < s.first_trajectory + s.trajectories \
         WHERE r.dataset_id = {id} AND s.sealed_at IS NULL AND r.staging_offset IS NOT NULL \
         GROUP BY s.idx"
    ));
    for row in rows.lines() {
        let (index, offset) = row.split_once('|').expect("idx|offset");
        let (index, offset): (u64, u64) = (index.parse().unwrap(), offset.parse().unwrap());
        let staging = c
            .data_dir
            .join(format!("datasets/{id}/shard-{index:05}.staging"));
        let len = std::fs::metadata(&staging).map_or(0, |m| m.len());
        assert!(
            offset + record <= len,
            "shard {index}: a result at offset {offset} is recorded but {} holds {len} bytes",
            staging.display()
        );
    }
}

fn integrity(c: &Coordinator) {
    assert_eq!(
        c.sql("PRAGMA integrity_check"),
        "ok",
        "the database is whole"
    );
}

/// The disk under the data directory fills during generation (a tmpfs with a little room
/// left), stays full past the lease timeout, then grows. `reserve_mb` 0 leaves the
/// coordinator to meet the full disk itself (ENOSPC, SQLITE_FULL); above it, the reserve
/// stops the intake first.
fn the_disk_fills_and_is_freed(reserve_mb: &str) {
    let test = format!("disk full (reserve {reserve_mb} MiB)");
    if skipped(&test, &["mount", "umount", "sqlite3"]) {
        return;
    }
    let (trajectories, nodes) = (400, 10);
    let dir = temp_dir();
    let data = dir.path().join("data");
    let disk = Tmpfs::mount(&data, 16 * 1024);
    let lease_timeout_s = 6;
    let c = Coordinator::start(
        &data,
        None,
        &[
            "--poll-interval-ms",
            "200",
            "--worker-timeout-s",
            "2",
            "--lease-timeout-s",
            &lease_timeout_s.to_string(),
            "--reserve-mb",
            reserve_mb,
        ],
    );
    let id = c.create_dataset(&spec(trajectories, nodes, 50));
    // Room above the reserve for about a quarter of the dataset's grids and shards.
    wait_until(
        Duration::from_secs(5),
        "a fresh look at the free space",
        || c.metric("fleet_storage_free_bytes").is_some(),
    );
    std::thread::sleep(Duration::from_millis(600));
    let free = metric(&c, "fleet_storage_free_bytes") as u64;
    let reserve = metric(&c, "fleet_storage_reserve_bytes") as u64;
    let room = 1024 * 1024;
    std::fs::write(
        data.join("ballast"),
        vec![0u8; (free - reserve - room) as usize],
    )
    .expect("the ballast fits");

    let mut workers: Vec<Process> = (0..2).map(|_| c.spawn_worker(1)).collect();
    wait_until(
        Duration::from_secs(120),
        "results refused for want of space",
        || metric(&c, "fleet_results_refused_storage_total") > 0.0,
    );
    let full_at = Instant::now();
    let done_when_full = c.progress(id)["progress"]["done"].as_u64().unwrap();
    assert_eq!(c.progress(id)["state"], "running");
    if reserve > 0 {
        // The reserve holds the outage steady: the operator sees it on every surface.
        assert_eq!(metric(&c, "fleet_storage_short"), 1.0);
        let view = c.progress(id);
        let storage = &view["storage"];
        assert_eq!(storage["short"], true, "{view}");
        let message = storage["message"].as_str().expect("a message while short");
        assert!(message.contains(data.to_str().unwrap()), "{message}");
        assert_eq!(c.first_snapshot()["storage"]["short"], true);
    }
    // The outage lasts past the lease timeout; meanwhile nothing breaks.
    while full_at.elapsed() < Duration::from_secs(lease_timeout_s + 3) {
        for w in &mut workers {
            assert!(w.is_running(), "a worker gave up on a full disk");
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    listed_shards_are_whole(&c, id);
    recorded_grids_are_staged(&c, id, nodes);
    integrity(&c);

    disk.resize(64 * 1024);
    let freed_at = Instant::now();
    wait_until(Duration::from_secs(30), "results taken again", || {
        c.progress(id)["progress"]["done"].as_u64().unwrap() > done_when_full
            || c.progress(id)["state"] == "completed"
    });
    let resumed = freed_at.elapsed();
    completed_exactly_once(&c, id, (trajectories, nodes), Duration::from_secs(180));
    let completed = freed_at.elapsed();
    assert_eq!(metric(&c, "fleet_storage_short"), 0.0);
    integrity(&c);
    let leftovers: Vec<_> = std::fs::read_dir(data.join(format!("datasets/{id}")))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".parquet"))
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
    let expiries = metric(&c, "fleet_lease_expiries_total");
    if reserve > 0 {
        // The lease clock stood still: no job was solved again for having waited.
        assert_eq!(expiries, 0.0, "leases expired while the disk was full");
    }
    eprintln!(
        "{test}: full after {done_when_full} of {trajectories} converged; full for {:.1} s; \
         resumed {:.2} s and completed {:.1} s after space was freed; {} results refused \
         and kept by the workers; lease expiries {expiries}; lost 0, duplicated 0",
        (freed_at - full_at).as_secs_f64(),
        resumed.as_secs_f64(),
        completed.as_secs_f64(),
        metric(&c, "fleet_results_refused_storage_total"),
    );
}

#[test]
fn a_full_disk_below_the_reserve_refuses_results_until_it_is_freed_and_loses_nothing() {
    the_disk_fills_and_is_freed("1");
}

#[test]
fn a_disk_that_fills_completely_loses_and_corrupts_nothing() {
    the_disk_fills_and_is_freed("0");
}

const TOKEN: &str = "faults-secret";

/// A coordinator in the net's hub, listening on every hub address (with a token, as a
/// fleet across hosts has), and reached by the test over its own link.
fn coordinator_in(net: &Net, data: &std::path::Path, timings: &[&str]) -> Coordinator {
    let place = Place {
        netns: Some(net.hub.clone()),
        bind: "0.0.0.0".into(),
        reach: net.hub_address.clone(),
    };
    Coordinator::start_at(place, data, Some(TOKEN), timings)
}

/// Waits until the fleet view (`GET /api/v1/workers`, the dashboard's fleet page) shows the
/// worker named `host` in `state`.
fn wait_for_state(c: &Coordinator, host: &str, state: &str, timeout: Duration) {
    let what = format!("worker {host} to be {state}");
    wait_until(timeout, &what, || {
        c.get("/api/v1/workers")
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w["host"] == host && w["state"] == state)
    });
}

#[test]
fn a_worker_host_cut_off_past_its_lease_comes_back_and_nothing_is_lost_or_duplicated() {
    let test = "partition";
    if skipped(test, &["ip", "sqlite3"]) {
        return;
    }
    let net = Net::new(2);
    let dir = temp_dir();
    let (trajectories, nodes) = (240, 8);
    let c = coordinator_in(
        &net,
        &dir.path().join("data"),
        &[
            "--poll-interval-ms",
            "200",
            "--worker-timeout-s",
            "2",
            "--lease-timeout-s",
            "4",
        ],
    );
    let id = c.create_dataset(&spec(trajectories, nodes, 60));
    let _steady = c.spawn_worker_in(&net.hosts[1], &net.hub_seen_from(1), "steady", 1);
    let mut cut = c.spawn_worker_in(&net.hosts[0], &net.hub_seen_from(0), "cut-off", 1);
    wait_for_state(&c, "cut-off", "alive", Duration::from_secs(60));
    let cut_id: i64 = c
        .sql("SELECT id FROM workers WHERE host = 'cut-off'")
        .parse()
        .unwrap();
    // Cut it while it holds leases, so that it is mid-job.
    let held = format!("SELECT COUNT(*) FROM jobs WHERE state = 'leased' AND worker_id = {cut_id}");
    wait_until(
        Duration::from_secs(60),
        "the worker to hold a lease",
        || c.sql(&held) != "0",
    );
    net.set_link(0, false);
    let cut_at = Instant::now();
    // The leases it holds once cut off, after a moment for a request already received to be
    // answered: read before the cut, a job could still be handed in between the read and
    // the cut (two jobs of 4 trajectories take the debug worker a few tens of ms).
    std::thread::sleep(Duration::from_millis(300));
    let leases_at_cut = c.sql(&format!(
        "SELECT id || ':' || lease_id FROM jobs WHERE state = 'leased' AND worker_id = {cut_id}"
    ));
    assert!(
        !leases_at_cut.is_empty(),
        "the cut-off worker held no lease at the cut"
    );
    wait_for_state(&c, "cut-off", "lost", Duration::from_secs(20));
    let lost_after = cut_at.elapsed();
    assert!(c.first_snapshot()["workers"]["lost"].as_i64() >= Some(1));
    // Its jobs went to the steady worker: each was leased again, under a newer lease (or
    // done, where its submission got through just before the cut).
    let mut released = 0;
    for job in leases_at_cut.lines() {
        let (job, lease) = job.split_once(':').unwrap();
        let again = format!("SELECT COUNT(*) FROM jobs WHERE id = {job} AND lease_id > {lease}");
        let done = format!("SELECT COUNT(*) FROM jobs WHERE id = {job} AND state = 'done'");
        wait_until(
            Duration::from_secs(30),
            "the cut-off worker's job to be re-leased",
            || c.sql(&again) == "1" || c.sql(&done) == "1",
        );
        released += usize::from(c.sql(&again) == "1");
    }
    assert!(released >= 1, "none of {leases_at_cut:?} was leased again");
    // Past the lease timeout, cut off all along, the worker solved what it held.
    while cut_at.elapsed() < Duration::from_secs(6) {
        assert!(cut.is_running(), "the cut-off worker gave up");
        std::thread::sleep(Duration::from_millis(200));
    }
    net.set_link(0, true);
    let restored_at = Instant::now();
    wait_for_state(&c, "cut-off", "alive", Duration::from_secs(60));
    let back_after = restored_at.elapsed();
    completed_exactly_once(&c, id, (trajectories, nodes), Duration::from_secs(180));
    // The late results were taken only where nobody had leased the job since: every job
    // the cut-off worker is credited with went to it in the job's latest lease.
    let stray = c.sql(&format!(
        "SELECT COUNT(*) FROM results r JOIN jobs j ON j.dataset_id = r.dataset_id \
         AND r.trajectory_id >= j.first_trajectory AND r.trajectory_id < j.first_trajectory + j.trajectories \
         WHERE r.worker_id = {cut_id} AND j.leased_to != {cut_id}"
    ));
    assert_eq!(
        stray, "0",
        "results stored from a lease that was not the latest"
    );
    eprintln!(
        "{test}: the cut-off worker was lost {:.1} s after the cut; of the {} leases it held \
         then, {released} went to the other worker; it was back {:.1} s after the link was \
         restored; lost 0, duplicated 0",
        lost_after.as_secs_f64(),
        leases_at_cut.lines().count(),
        back_after.as_secs_f64(),
    );
}

/// Seconds from the first recorded trajectory to the dataset's completion.
fn generation_seconds(c: &Coordinator, id: i64) -> f64 {
    let view = c.progress(id);
    let (first, last) = (
        view["first_done_at_ms"].as_i64().unwrap(),
        view["finished_at_ms"].as_i64().unwrap(),
    );
    (last - first) as f64 / 1000.0
}

/// How the slow link is made on this kernel: a qdisc, and where the qdisc cannot, a loss in
/// per cent that iptables applies and a delay each way that a relay in the worker's host adds
/// (`delay-relay`).
struct Shaping<'a> {
    qdisc: &'a [&'a str],
    loss_percent: Option<u32>,
    relay_delay_ms: Option<u64>,
}

/// One dataset generated by one worker host, its link shaped as `shaping` says (none:
/// clean); returns trajectories per second.
fn generate_over(shaping: Option<&Shaping>, trajectories: usize, nodes: usize) -> f64 {
    let net = Net::new(1);
    if let Some(shaping) = shaping {
        net.shape(0, shaping.qdisc).expect("the qdisc applies");
        if let Some(percent) = shaping.loss_percent {
            net.lose(0, percent).expect("the loss applies");
        }
    }
    let dir = temp_dir();
    let c = coordinator_in(
        &net,
        &dir.path().join("data"),
        &["--poll-interval-ms", "200", "--lease-timeout-s", "30"],
    );
    let id = c.create_dataset(&spec(trajectories, nodes, 60));
    let hub = net.hub_seen_from(0);
    // The relay listens on the coordinator's own port on the host's loopback.
    let relay = shaping.and_then(|s| s.relay_delay_ms).map(|ms| {
        let port = c.grpc.rsplit_once(':').map_or("", |(_, port)| port);
        let child = Command::new("ip")
            .args(["netns", "exec", &net.hosts[0]])
            .arg(env!("CARGO_BIN_EXE_delay-relay"))
            .args([
                format!("127.0.0.1:{port}"),
                format!("{hub}:{port}"),
                ms.to_string(),
            ])
            .spawn()
            .expect("the relay starts");
        Process(child)
    });
    let to = if relay.is_some() {
        "127.0.0.1"
    } else {
        hub.as_str()
    };
    let _worker = c.spawn_worker_in(&net.hosts[0], to, "far", 2);
    completed_exactly_once(&c, id, (trajectories, nodes), Duration::from_secs(240));
    trajectories as f64 / generation_seconds(&c, id)
}

#[test]
fn a_slow_lossy_link_completes_generation_with_nothing_lost_or_duplicated() {
    let test = "slow link";
    if skipped(test, &["ip", "tc", "sqlite3"]) {
        return;
    }
    let (trajectories, nodes) = (240, 8);
    let netem = ["netem", "delay", "200ms", "loss", "5%", "rate", "2mbit"];
    // Without sch_netem (some kernels leave it out) the link is capped by a token bucket at
    // the same rate, and loses 5 % of its packets each way by iptables' statistic match; the
    // delay is then missing, which the output says.
    let tbf = ["tbf", "rate", "2mbit", "burst", "16kb", "latency", "400ms"];
    let probe = Net::new(1);
    let shaping = match probe.shape(0, &netem) {
        Ok(()) => Shaping {
            qdisc: &netem,
            loss_percent: None,
            relay_delay_ms: None,
        },
        Err(e) => {
            let loss = probe.lose(0, 5);
            eprintln!(
                "{test}: this kernel has no netem qdisc ({e}); shaping with tbf (rate cap), a \
                 200 ms delay each way by a relay in the worker's host, and {}",
                match &loss {
                    Ok(()) => "5 % loss each way by iptables".to_owned(),
                    Err(e) => format!("no loss (iptables: {e})"),
                }
            );
            Shaping {
                qdisc: &tbf,
                loss_percent: loss.is_ok().then_some(5),
                relay_delay_ms: Some(200),
            }
        }
    };
    drop(probe);
    let clean = generate_over(None, trajectories, nodes);
    let slow = generate_over(Some(&shaping), trajectories, nodes);
    eprintln!(
        "{test}: {trajectories} trajectories at K = {nodes} with one 2-thread worker host: clean link \
         {clean:.1} trajectories/s, over `{}`{} {slow:.1} trajectories/s; lost 0, duplicated 0",
        shaping.qdisc.join(" "),
        shaping
            .loss_percent
            .map_or(String::new(), |p| format!(" with {p} % loss each way"))
            + &shaping.relay_delay_ms.map_or(String::new(), |ms| format!(
                " and {ms} ms of delay each way"
            ))
    );
}
