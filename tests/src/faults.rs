//! What the fault tests (`tests/tests/faults.rs`) build around the real binaries: a small
//! file system for the data directory, test hosts in network namespaces joined by veth
//! pairs, and `tc` on their links. Each piece undoes itself when dropped, so a failing test
//! leaves no mount, namespace or interface behind.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};

/// Runs a command, panicking with its output if it fails.
pub fn run(program: &str, args: &[&str]) -> String {
    let output = Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{program} {args:?} does not start: {e}"));
    assert!(
        output.status.success(),
        "{program} {args:?} failed: {}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

fn found(program: &str) -> bool {
    Command::new(program)
        .arg("-V")
        .output()
        .is_ok_and(|o| o.status.success())
        || Command::new(program)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
}

/// Why a fault test cannot run here, if it cannot: it needs root (to mount and to make
/// namespaces) and these programs. The tests print this and skip only then.
pub fn missing(programs: &[&str]) -> Option<String> {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let root = status
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|ids| ids.split_whitespace().nth(1))
        == Some("0");
    if !root {
        return Some("it needs root (CI runs as root)".into());
    }
    let absent: Vec<&str> = programs.iter().copied().filter(|p| !found(p)).collect();
    (!absent.is_empty()).then(|| format!("{} not found (.ci/run installs them)", absent.join(", ")))
}

/// Rows of one query on a SQLite database through the `sqlite3` shell, `|`-separated.
pub fn sqlite(db: &Path, query: &str) -> String {
    let db = db.to_str().expect("a UTF-8 path");
    run("sqlite3", &["-cmd", ".timeout 10000", db, query])
        .trim()
        .to_owned()
}

/// A tmpfs of a given size mounted on a directory, unmounted when dropped.
pub struct Tmpfs {
    pub path: PathBuf,
}

impl Tmpfs {
    pub fn mount(path: &Path, size_kib: u64) -> Self {
        std::fs::create_dir_all(path).expect("the mount point is made");
        let size = format!("size={size_kib}k");
        run(
            "mount",
            &["-t", "tmpfs", "-o", &size, "tmpfs", path.to_str().unwrap()],
        );
        Self {
            path: path.to_owned(),
        }
    }

    /// Grows (or shrinks) the file system in place: the files on it stay.
    pub fn resize(&self, size_kib: u64) {
        let options = format!("remount,size={size_kib}k");
        run("mount", &["-o", &options, self.path.to_str().unwrap()]);
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        // Lazily: a process still holding a file must not keep the mount alive.
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

/// Test hosts in network namespaces: `hub` for the coordinator, reached from the test's own
/// namespace over one veth pair, and one namespace per worker host, each joined to the hub
/// by its own veth pair. Only addresses of these links are used (10.231.R.0/24 between the
/// test and the hub, R per net so that concurrent runs differ; 10.233.i.0/24 between the hub
/// and host i, which only those two namespaces see). Deleted when dropped.
pub struct Net {
    pub hub: String,
    pub hosts: Vec<String>,
    /// The hub's address as the test reaches it.
    pub hub_address: String,
    root_link: String,
}

static NETS: AtomicU32 = AtomicU32::new(0);

impl Net {
    pub fn new(hosts: usize) -> Self {
        let n = NETS.fetch_add(1, Ordering::SeqCst);
        let tag = format!("{}{n}", std::process::id() % 100_000);
        let subnet = (std::process::id() * 7 + n * 13) % 200 + 20;
        // Built whole first, so that a step failing below still deletes what was made.
        let net = Self {
            hub: format!("fthub{tag}"),
            hosts: (0..hosts).map(|i| format!("fth{i}x{tag}")).collect(),
            hub_address: format!("10.231.{subnet}.2"),
            root_link: format!("ftr{tag}"),
        };
        run("ip", &["netns", "add", &net.hub]);
        run("ip", &["-n", &net.hub, "link", "set", "lo", "up"]);
        // The test's side, then every host's.
        run(
            "ip",
            &[
                "link",
                "add",
                &net.root_link,
                "type",
                "veth",
                "peer",
                "name",
                "uplink",
                "netns",
                &net.hub,
            ],
        );
        let root_address = format!("10.231.{subnet}.1/24");
        run("ip", &["addr", "add", &root_address, "dev", &net.root_link]);
        run("ip", &["link", "set", &net.root_link, "up"]);
        let hub_address = format!("{}/24", net.hub_address);
        run(
            "ip",
            &["-n", &net.hub, "addr", "add", &hub_address, "dev", "uplink"],
        );
        run("ip", &["-n", &net.hub, "link", "set", "uplink", "up"]);
        for i in 0..hosts {
            let host = net.hosts[i].clone();
            run("ip", &["netns", "add", &host]);
            run("ip", &["-n", &host, "link", "set", "lo", "up"]);
            let link = Self::hub_link(i);
            run(
                "ip",
                &[
                    "-n", &net.hub, "link", "add", &link, "type", "veth", "peer", "name", "eth0",
                    "netns", &host,
                ],
            );
            let (hub_side, host_side) = (
                format!("{}/24", net.hub_seen_from(i)),
                format!("10.233.{i}.2/24"),
            );
            run(
                "ip",
                &["-n", &net.hub, "addr", "add", &hub_side, "dev", &link],
            );
            run("ip", &["-n", &net.hub, "link", "set", &link, "up"]);
            run(
                "ip",
                &["-n", &host, "addr", "add", &host_side, "dev", "eth0"],
            );
            run("ip", &["-n", &host, "link", "set", "eth0", "up"]);
        }
        net
    }

    /// The hub's end of host i's link.
    fn hub_link(i: usize) -> String {
        format!("host{i}")
    }

    /// The hub's address as host i reaches it.
    pub fn hub_seen_from(&self, i: usize) -> String {
        format!("10.233.{i}.1")
    }

    /// Cuts host i off (its link goes down at the hub: nothing passes either way, and no
    /// reset tells either side), or joins it again.
    pub fn set_link(&self, i: usize, up: bool) {
        let state = if up { "up" } else { "down" };
        run(
            "ip",
            &["-n", &self.hub, "link", "set", &Self::hub_link(i), state],
        );
    }

    /// Shapes host i's outgoing traffic with `tc`: `qdisc` is the arguments after
    /// `root`, e.g. `["netem", "delay", "200ms", "loss", "5%", "rate", "2mbit"]`.
    /// Returns the error when the kernel lacks the qdisc.
    pub fn shape(&self, i: usize, qdisc: &[&str]) -> Result<(), String> {
        let mut args = vec!["-n", &self.hosts[i], "qdisc", "add", "dev", "eth0", "root"];
        args.extend_from_slice(qdisc);
        let output = Command::new("tc")
            .args(&args)
            .output()
            .map_err(|e| e.to_string())?;
        if output.status.success() {
            Ok(())
        } else {
            Err(String::from_utf8_lossy(&output.stderr).trim().to_owned())
        }
    }
}

impl Net {
    /// Drops each packet host i receives, and each the hub receives from it, with probability
    /// `percent` / 100: the kernel's `statistic` match through `iptables-legacy`, for kernels
    /// without netem's `loss`. The rules go with the namespaces. Returns the error where
    /// iptables or the match is missing.
    pub fn lose(&self, i: usize, percent: u32) -> Result<(), String> {
        let probability = format!("{}", f64::from(percent) / 100.0);
        let link = Self::hub_link(i);
        for (ns, dev) in [(&self.hosts[i], "eth0"), (&self.hub, link.as_str())] {
            let output = Command::new("ip")
                .args([
                    "netns",
                    "exec",
                    ns,
                    "iptables-legacy",
                    "-A",
                    "INPUT",
                    "-i",
                    dev,
                ])
                .args(["-m", "statistic", "--mode", "random", "--probability"])
                .args([probability.as_str(), "-j", "DROP"])
                .output()
                .map_err(|e| e.to_string())?;
            if !output.status.success() {
                return Err(String::from_utf8_lossy(&output.stderr).trim().to_owned());
            }
        }
        Ok(())
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        // Deleting a namespace deletes its interfaces, and so the veth peers outside it.
        for ns in self.hosts.iter().chain(std::iter::once(&self.hub)) {
            let _ = Command::new("ip")
                .args(["netns", "del", ns])
                .stderr(std::process::Stdio::null())
                .status();
        }
        let _ = Command::new("ip")
            .args(["link", "del", &self.root_link])
            .stderr(std::process::Stdio::null())
            .status();
    }
}
