//! Every Zenoh config we ship loads, and says multicast scouting is off by itself (not only
//! because the binaries force it off). The mutual-TLS configs in `deploy/zenoh/tls/` also allow
//! TLS links only, with client certificates, gossip off and (the router) access control that
//! denies by default; and they are exactly what `deploy/pki.sh` writes for the example site.

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use loggrip_common::cli::ZenohArgs;

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn json5_in(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json5"))
        .collect();
    files.sort();
    files
}

/// The mutual-TLS configs (`deploy/zenoh/tls/`, written by `deploy/pki.sh`).
fn tls_configs() -> Vec<PathBuf> {
    let files = json5_in(&deploy_dir().join("zenoh/tls"));
    let names: Vec<String> = files
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    assert_eq!(
        names,
        ["edge.json5", "operator.json5", "router.json5"],
        "expected the TLS router, edge and operator configs"
    );
    files
}

/// Every config we ship: `deploy/zenoh/*.json5` and `deploy/zenoh/tls/*.json5`.
fn configs() -> Vec<PathBuf> {
    let mut files = json5_in(&deploy_dir().join("zenoh"));
    assert!(
        files.len() >= 4,
        "expected dev-peer, router, edge and operator configs: {files:?}"
    );
    files.extend(tls_configs());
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

fn get(config: &zenoh::Config, key: &str, file: &Path) -> String {
    config
        .get_json(key)
        .unwrap_or_else(|e| panic!("{}: {key}: {e}", file.display()))
}

#[test]
fn tls_configs_allow_only_mutual_tls_and_the_router_denies_by_default() {
    for file in tls_configs() {
        let config = zenoh_like_load(&file);
        let get = |key| get(&config, key, &file);
        let name = file.display();
        assert_eq!(get("scouting/gossip/enabled"), "false", "{name}");
        assert_eq!(get("transport/link/protocols"), r#"["tls"]"#, "{name}");
        assert_eq!(get("transport/link/tls/enable_mtls"), "true", "{name}");
        assert_ne!(
            get("transport/link/tls/root_ca_certificate"),
            "null",
            "{name}"
        );
        assert_eq!(
            get("transport/link/tls/verify_name_on_connect"),
            "true",
            "{name}"
        );
        let endpoints = if get("mode") == r#""router""# {
            assert_eq!(get("access_control/enabled"), "true", "{name}");
            assert_eq!(
                get("access_control/default_permission"),
                r#""deny""#,
                "{name}"
            );
            assert_ne!(
                get("transport/link/tls/listen_certificate"),
                "null",
                "{name}"
            );
            assert_ne!(
                get("transport/link/tls/listen_private_key"),
                "null",
                "{name}"
            );
            get("listen/endpoints")
        } else {
            assert_eq!(get("mode"), r#""client""#, "{name}");
            assert_ne!(
                get("transport/link/tls/connect_certificate"),
                "null",
                "{name}"
            );
            assert_ne!(
                get("transport/link/tls/connect_private_key"),
                "null",
                "{name}"
            );
            assert_eq!(get("listen/endpoints"), "[]", "{name}");
            get("connect/endpoints")
        };
        let endpoints: Vec<String> = serde_json::from_str(&endpoints).unwrap();
        assert!(!endpoints.is_empty(), "{name}");
        assert!(
            endpoints.iter().all(|e| e.starts_with("tls/")),
            "{name}: {endpoints:?}"
        );
    }
}

/// `deploy/zenoh/tls/` is `deploy/pki.sh`'s output for the example site, byte for byte, so the
/// shipped ACL is the one `tests/tests/tls_acl.rs` runs (there with its own paths and port).
#[test]
fn tls_configs_are_what_pki_sh_writes_for_the_example_site() {
    if !std::process::Command::new("openssl")
        .arg("version")
        .output()
        .is_ok_and(|o| o.status.success())
    {
        println!("SKIPPED: openssl is not installed; deploy/pki.sh needs it");
        return;
    }
    let out = std::env::temp_dir().join(format!("loggrip-deploy-pki-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let done = std::process::Command::new("bash")
        .arg(deploy_dir().join("pki.sh"))
        .args(["--site", "site-a", "--out"])
        .arg(&out)
        .args(["--edge", "forwarder-1", "--edge", "forwarder-2"])
        .args([
            "--operator",
            "station-1",
            "--paths-prefix",
            "/etc/loggrip/pki",
        ])
        .output()
        .unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let tls = deploy_dir().join("zenoh/tls");
    for (shipped, written) in [
        ("router.json5", "router.json5"),
        ("edge.json5", "edge-forwarder-1.json5"),
        ("operator.json5", "operator-station-1.json5"),
    ] {
        let shipped_text = std::fs::read_to_string(tls.join(shipped)).unwrap();
        let written_text = std::fs::read_to_string(out.join("zenoh").join(written)).unwrap();
        assert!(
            shipped_text == written_text,
            "deploy/zenoh/tls/{shipped} differs from what deploy/pki.sh writes ({written}); \
             regenerate it (see the example in `deploy/pki.sh --help`)"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}
