//! Every Zenoh config we ship loads, and says multicast scouting is off by itself (not only
//! because the binaries force it off).

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use loggrip_common::cli::ZenohArgs;

fn configs() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json5"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 4,
        "expected dev-peer, router, edge and operator configs: {files:?}"
    );
    files
}

#[test]
fn every_shipped_config_disables_multicast_on_its_own() {
    for file in configs() {
        let raw = zenoh_like_load(&file);
        assert_eq!(
            raw.get_json("scouting/multicast/enabled").unwrap(),
            "false",
            "{}",
            file.display()
        );
    }
}

#[test]
fn every_shipped_config_loads_through_the_binaries_path() {
    for file in configs() {
        let args = ZenohArgs {
            config: Some(file.clone()),
            ..ZenohArgs::default()
        };
        let config =
            loggrip_net::zenoh_config(&args).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        let listen = config.get_json("listen/endpoints").unwrap();
        let connect = config.get_json("connect/endpoints").unwrap();
        for endpoints in [listen, connect] {
            assert!(
                !endpoints.contains("0.0.0.0") && !endpoints.contains("[::]"),
                "{}: shipped configs stay on loopback: {endpoints}",
                file.display()
            );
        }
    }
}

/// Loads a config with no loggrip overrides at all.
fn zenoh_like_load(file: &Path) -> zenoh::Config {
    zenoh::Config::from_file(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()))
}
