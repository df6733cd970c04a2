//! Settings precedence of the coordinator: flags over environment over the TOML file.

use system_tests::{Coordinator, temp_dir};

fn create(c: &Coordinator, trajectories: u64) -> (u16, serde_json::Value) {
    c.request(
        "POST",
        "/api/v1/datasets",
        Some(&format!(
            r#"{{"objective":"qoc","trajectories":{trajectories},"nodes":6,"seed":1}}"#
        )),
        None,
    )
}

#[test]
fn the_toml_file_sets_defaults_that_flags_override() {
    let dir = temp_dir();
    let config = dir.path().join("coordinator.toml");
    std::fs::write(&config, "max_trajectories = 5\nmax_attempts = 2\n").unwrap();
    let path = config.to_str().unwrap();

    let c = Coordinator::start(&dir.path().join("a"), None, &["--config", path]);
    assert_eq!(create(&c, 5).0, 201);
    let (status, body) = create(&c, 6);
    assert_eq!(
        (status, body["field"].as_str()),
        (400, Some("trajectories")),
        "{body}"
    );

    let c = Coordinator::start(
        &dir.path().join("b"),
        None,
        &["--config", path, "--max-trajectories", "8"],
    );
    assert_eq!(create(&c, 8).0, 201, "the flag wins over the file");
    assert_eq!(create(&c, 9).0, 400);
}

#[test]
fn an_unknown_key_in_the_toml_file_is_named() {
    let dir = temp_dir();
    let config = dir.path().join("coordinator.toml");
    std::fs::write(&config, "max_trajectorys = 5\n").unwrap();
    let output = std::process::Command::new(&system_tests::binaries().coordinator)
        .args(["serve", "--config", config.to_str().unwrap()])
        .output()
        .expect("the coordinator runs");
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("config.max_trajectorys"), "{stderr}");
}
