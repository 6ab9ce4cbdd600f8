//! loggrip-net: the only place where loggrip's plain-data protocol meets zenoh's types.
//!
//! Both binaries open their Zenoh session through [`open_session`] (so every session gets the
//! same safety overrides, multicast scouting off first of all) and publish through
//! [`declare_publisher`] (so every channel gets the QoS that `loggrip_common::protocol::keys`
//! assigns it). Everything above this crate speaks `loggrip_common` types only.

use loggrip_common::cli::{EndpointError, ZenohArgs};
use loggrip_common::protocol::SessionEpoch;
use loggrip_common::protocol::keys::{Channel, Congestion, Priority};

/// Why a session or a declaration could not be made.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh config file {file}: {detail}")]
    ConfigFile { file: String, detail: String },
    #[error("zenoh config: cannot set {key} = {value}: {detail}")]
    Override {
        key: &'static str,
        value: String,
        detail: String,
    },
    #[error(transparent)]
    Endpoint(#[from] EndpointError),
    #[error("cannot open the zenoh session: {detail}")]
    Open { detail: String },
    #[error("cannot declare {what} on {key}: {detail}")]
    Declare {
        what: &'static str,
        key: String,
        detail: String,
    },
}

/// Builds the zenoh configuration: `--config` (or zenoh's defaults), then the overrides of
/// [`ZenohArgs::overrides`], multicast scouting off first.
pub fn zenoh_config(args: &ZenohArgs) -> Result<zenoh::Config, NetError> {
    let overrides = args.overrides()?;
    let mut config = match &args.config {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| NetError::ConfigFile {
            file: path.display().to_string(),
            detail: e.to_string(),
        })?,
        None => zenoh::Config::default(),
    };
    for o in overrides {
        config
            .insert_json5(o.key, &o.value)
            .map_err(|e| NetError::Override {
                key: o.key,
                value: o.value.clone(),
                detail: e.to_string(),
            })?;
    }
    Ok(config)
}

/// Opens a Zenoh session as `args` say.
pub async fn open_session(args: &ZenohArgs) -> Result<zenoh::Session, NetError> {
    let config = zenoh_config(args)?;
    zenoh::open(config).await.map_err(|e| NetError::Open {
        detail: e.to_string(),
    })
}

/// Zenoh's priority for one of ours.
pub fn priority(p: Priority) -> zenoh::qos::Priority {
    use zenoh::qos::Priority as Z;
    match p {
        Priority::RealTime => Z::RealTime,
        Priority::InteractiveHigh => Z::InteractiveHigh,
        Priority::InteractiveLow => Z::InteractiveLow,
        Priority::DataHigh => Z::DataHigh,
        Priority::Data => Z::Data,
        Priority::DataLow => Z::DataLow,
        Priority::Background => Z::Background,
    }
}

/// Zenoh's congestion control for one of ours.
pub fn congestion(c: Congestion) -> zenoh::qos::CongestionControl {
    match c {
        Congestion::Drop => zenoh::qos::CongestionControl::Drop,
        Congestion::Block => zenoh::qos::CongestionControl::Block,
    }
}

/// Declares a publisher on `key` with the QoS of `channel`.
pub async fn declare_publisher(
    session: &zenoh::Session,
    key: String,
    channel: Channel,
) -> Result<zenoh::pubsub::Publisher<'static>, NetError> {
    let qos = channel.qos();
    session
        .declare_publisher(key.clone())
        .priority(priority(qos.priority))
        .congestion_control(congestion(qos.congestion))
        .express(qos.express)
        .await
        .map_err(|e| NetError::Declare {
            what: "a publisher",
            key,
            detail: e.to_string(),
        })
}

/// A fresh session epoch: random per process start (seeded by the OS through std's
/// `RandomState`, mixed with the clock and the process id).
pub fn new_epoch() -> SessionEpoch {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.write_u32(std::process::id());
    SessionEpoch(h.finish())
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::cli::SessionMode;

    #[test]
    fn built_config_has_multicast_off_and_loopback_listener() {
        let config = zenoh_config(&ZenohArgs::default()).unwrap();
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        assert_eq!(config.get_json("mode").unwrap(), "\"peer\"");
        assert!(
            config
                .get_json("listen/endpoints")
                .unwrap()
                .contains("tcp/127.0.0.1:0")
        );
    }

    /// A hostile or careless config file asks for multicast scouting; the built config must
    /// still have it off. (No session is opened here: nothing is sent anywhere.)
    #[test]
    fn config_file_cannot_turn_multicast_on() {
        let dir = std::env::temp_dir().join(format!("loggrip-net-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("on.json5");
        std::fs::write(
            &file,
            "{ mode: 'peer', scouting: { multicast: { enabled: true } } }",
        )
        .unwrap();
        let args = ZenohArgs {
            config: Some(file),
            ..ZenohArgs::default()
        };
        let config = zenoh_config(&args).unwrap();
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        let missing = ZenohArgs {
            config: Some(dir.join("missing.json5")),
            ..ZenohArgs::default()
        };
        let err = zenoh_config(&missing).unwrap_err().to_string();
        assert!(err.contains("missing.json5"), "{err}");
    }

    #[test]
    fn endpoints_are_checked_before_zenoh_sees_them() {
        let args =
            ZenohArgs::connecting_to(SessionMode::Client, &["udp/224.0.0.224:7446".into()], &[]);
        assert!(matches!(zenoh_config(&args), Err(NetError::Endpoint(_))));
    }

    #[test]
    fn epochs_differ() {
        assert_ne!(new_epoch(), new_epoch());
    }
}
