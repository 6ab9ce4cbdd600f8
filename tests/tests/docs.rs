//! The docs say what the code does: the key table of docs/protocol.md against
//! `protocol::keys`, and the README's test command against `.ci/run`.

use std::path::Path;

use loggrip_common::protocol::keys::{Channel, Congestion};

fn read(rel: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn protocol_key_table_matches_the_code() {
    let doc = read("docs/protocol.md");
    for channel in Channel::ALL {
        let key = format!("`loggrip/<site>/<machine>/{}`", channel.suffix());
        let row = doc
            .lines()
            .find(|l| l.starts_with(&format!("| {key} |")))
            .unwrap_or_else(|| panic!("docs/protocol.md has no row for {key}"));
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        // | key | carries | rate | priority | congestion | express | size |
        let qos = channel.qos();
        assert_eq!(cells[4], format!("{:?}", qos.priority), "priority of {key}");
        let congestion = match qos.congestion {
            Congestion::Drop => "Drop",
            Congestion::Block => "Block",
        };
        assert_eq!(cells[5], congestion, "congestion of {key}");
        assert_eq!(
            cells[6],
            if qos.express { "yes" } else { "no" },
            "express of {key}"
        );
    }
}

#[test]
fn ci_runs_the_readme_test_command() {
    let readme = read("README.md");
    let ci = read(".ci/run");
    let test_command = "cargo test --workspace";
    assert!(
        readme.contains(test_command),
        "README.md must give `{test_command}`"
    );
    assert!(
        ci.lines().any(|l| l.trim() == test_command),
        ".ci/run must run exactly `{test_command}`"
    );
    for step in [
        "cargo fmt --all --check",
        "cargo clippy --workspace --all-targets",
    ] {
        assert!(ci.contains(step), ".ci/run must run `{step}`");
    }
}
