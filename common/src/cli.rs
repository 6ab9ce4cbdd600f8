//! The Zenoh session arguments every loggrip binary takes, as zenoh's own examples spell them:
//! `--config FILE`, `--mode`, `--connect ENDPOINT`, `--listen ENDPOINT`.
//!
//! This module only turns arguments into configuration *overrides* (json5 key, json5 value), so
//! it stays free of zenoh and of I/O; the binaries apply them to a `zenoh::Config` in that order,
//! after loading `--config`. Two overrides are always applied:
//! - `scouting/multicast/enabled = false`: multicast scouting sends to 224.0.0.224, which is
//!   off limits for loggrip (sites connect with explicit endpoints), so no config can turn it on;
//! - without `--config` and `--listen`, a peer or router listens on `tcp/127.0.0.1:0` only
//!   (zenoh's own default is every interface). To listen beyond loopback, say so.

use std::path::PathBuf;

/// Zenoh session role.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SessionMode {
    /// Talks directly to the peers it connects to or that connect to it.
    Peer,
    /// Talks only through the router(s) it connects to.
    Client,
    /// Routes for clients and peers.
    Router,
}

impl SessionMode {
    fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

/// How to reach the other side over Zenoh.
#[derive(Clone, Debug, Default, clap::Args)]
#[command(next_help_heading = "Zenoh session")]
pub struct ZenohArgs {
    /// A zenoh json5 configuration file (see deploy/*.json5). The options below override it.
    /// Multicast scouting is switched off whatever the file says.
    #[arg(long, short = 'c', value_name = "FILE", env = "LOGGRIP_ZENOH_CONFIG")]
    pub config: Option<PathBuf>,

    /// Session mode [default: the config file's, else peer].
    #[arg(long, short = 'm', value_enum)]
    pub mode: Option<SessionMode>,

    /// Endpoint to connect to, e.g. `tcp/127.0.0.1:7447` (repeat for several).
    #[arg(long, short = 'e', value_name = "ENDPOINT")]
    pub connect: Vec<String>,

    /// Endpoint to listen on, e.g. `tcp/127.0.0.1:7447` (repeat for several)
    /// [default without --config: tcp/127.0.0.1:0].
    #[arg(long, short = 'l', value_name = "ENDPOINT")]
    pub listen: Vec<String>,
}

/// One configuration override: a json5 path into zenoh's config and a json5 value.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigOverride {
    pub key: &'static str,
    pub value: String,
}

/// An endpoint we refuse, with the reason.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EndpointError {
    #[error("endpoint {endpoint:?} is not of the form PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")]
    NoProtocol { endpoint: String },
    #[error("endpoint {endpoint:?}: unknown protocol {protocol:?} (known: {known})")]
    UnknownProtocol {
        endpoint: String,
        protocol: String,
        known: &'static str,
    },
    #[error(
        "endpoint {endpoint:?} is a multicast address; loggrip connects with explicit unicast endpoints"
    )]
    Multicast { endpoint: String },
}

const KNOWN_PROTOCOLS: &str = "tcp, tls, quic, udp, ws, unixsock-stream";

/// Checks an endpoint's shape; zenoh checks the rest when it opens the session.
pub fn check_endpoint(endpoint: &str) -> Result<(), EndpointError> {
    let Some((protocol, address)) = endpoint.split_once('/') else {
        return Err(EndpointError::NoProtocol {
            endpoint: endpoint.to_owned(),
        });
    };
    if address.is_empty() {
        return Err(EndpointError::NoProtocol {
            endpoint: endpoint.to_owned(),
        });
    }
    if !KNOWN_PROTOCOLS.split(", ").any(|p| p == protocol) {
        return Err(EndpointError::UnknownProtocol {
            endpoint: endpoint.to_owned(),
            protocol: protocol.to_owned(),
            known: KNOWN_PROTOCOLS,
        });
    }
    // Host part: `1.2.3.4:port`, `[ff02::1]:port`; stop at metadata (`?`) and config (`#`).
    let host = address
        .split(['?', '#'])
        .next()
        .unwrap_or_default()
        .rsplit_once(':')
        .map_or(address, |(h, _)| h)
        .trim_start_matches('[')
        .trim_end_matches(']');
    if let Ok(ip) = host.parse::<std::net::IpAddr>()
        && ip.is_multicast()
    {
        return Err(EndpointError::Multicast {
            endpoint: endpoint.to_owned(),
        });
    }
    Ok(())
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".to_owned())
}

impl ZenohArgs {
    /// Arguments for a session connecting to `endpoints` (tests, tools).
    pub fn connecting_to(mode: SessionMode, endpoints: &[String], listen: &[String]) -> Self {
        Self {
            config: None,
            mode: Some(mode),
            connect: endpoints.to_vec(),
            listen: listen.to_vec(),
        }
    }

    /// The overrides to apply, in order, on top of `--config` (or zenoh's defaults).
    pub fn overrides(&self) -> Result<Vec<ConfigOverride>, EndpointError> {
        for e in self.connect.iter().chain(&self.listen) {
            check_endpoint(e)?;
        }
        let mut out = vec![ConfigOverride {
            key: "scouting/multicast/enabled",
            value: "false".into(),
        }];
        let mode = self
            .mode
            .or(self.config.is_none().then_some(SessionMode::Peer));
        if let Some(mode) = mode {
            out.push(ConfigOverride {
                key: "mode",
                value: format!("{:?}", mode.as_str()),
            });
        }
        if !self.connect.is_empty() {
            out.push(ConfigOverride {
                key: "connect/endpoints",
                value: json_list(&self.connect),
            });
        }
        if !self.listen.is_empty() {
            out.push(ConfigOverride {
                key: "listen/endpoints",
                value: json_list(&self.listen),
            });
        } else if self.config.is_none() && mode != Some(SessionMode::Client) {
            out.push(ConfigOverride {
                key: "listen/endpoints",
                value: json_list(&["tcp/127.0.0.1:0".to_owned()]),
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn value<'a>(o: &'a [ConfigOverride], key: &str) -> Option<&'a str> {
        o.iter().find(|c| c.key == key).map(|c| c.value.as_str())
    }

    #[test]
    fn multicast_is_always_off() {
        let cases = [
            ZenohArgs::default(),
            ZenohArgs {
                config: Some("deploy/edge.json5".into()),
                ..ZenohArgs::default()
            },
            ZenohArgs::connecting_to(SessionMode::Client, &["tcp/127.0.0.1:7447".into()], &[]),
        ];
        for args in cases {
            let o = args.overrides().unwrap();
            assert_eq!(o[0].key, "scouting/multicast/enabled");
            assert_eq!(o[0].value, "false");
        }
    }

    #[test]
    fn defaults_listen_on_loopback_only() {
        let o = ZenohArgs::default().overrides().unwrap();
        assert_eq!(value(&o, "mode"), Some("\"peer\""));
        assert_eq!(value(&o, "listen/endpoints"), Some("[\"tcp/127.0.0.1:0\"]"));
        // A config file keeps its own mode and listeners.
        let with_file = ZenohArgs {
            config: Some("x.json5".into()),
            ..ZenohArgs::default()
        };
        let o = with_file.overrides().unwrap();
        assert_eq!(value(&o, "mode"), None);
        assert_eq!(value(&o, "listen/endpoints"), None);
    }

    #[test]
    fn endpoints_become_json_lists() {
        let args = ZenohArgs::connecting_to(
            SessionMode::Client,
            &["tcp/127.0.0.1:7447".into(), "tcp/[::1]:7447".into()],
            &[],
        );
        let o = args.overrides().unwrap();
        assert_eq!(
            value(&o, "connect/endpoints"),
            Some("[\"tcp/127.0.0.1:7447\",\"tcp/[::1]:7447\"]")
        );
        assert_eq!(
            value(&o, "listen/endpoints"),
            None,
            "a client does not listen"
        );
    }

    #[test]
    fn bad_endpoints_are_refused_with_a_reason() {
        for (e, want) in [
            ("127.0.0.1:7447", "PROTOCOL/ADDRESS"),
            ("tcp/", "PROTOCOL/ADDRESS"),
            ("carrier-pigeon/x", "unknown protocol"),
            ("udp/224.0.0.224:7446", "multicast"),
            ("udp/[ff02::1]:7446", "multicast"),
        ] {
            let err = check_endpoint(e).unwrap_err().to_string();
            assert!(err.contains(want), "{e}: {err}");
        }
        assert!(check_endpoint("tls/localhost:7447").is_ok());
        assert!(check_endpoint("tcp/127.0.0.1:7447#iface=lo").is_ok());
    }
}
