//! loggrip-common: what the edge and the operator share, and nothing else.
//!
//! - [`protocol`]: every message that crosses Zenoh, the key expressions they travel on, and the
//!   one codec ([`protocol::encode`] / [`protocol::decode`]) both sides call. Call sites never name
//!   postcard.
//! - [`graspable`]: the grapple's graspable range (the paper's eq. 1-11), pure geometry, so the
//!   operator can draw and explain a verdict the edge computed.
//! - [`auth`]: signed payloads (ed25519), the edge's allow-list of operator keys, key files.
//! - [`cli`] (feature `cli`): the Zenoh session arguments every binary takes, as plain data.
//!
//! This crate knows no async runtime and no network, and reads no files but key files
//! ([`auth::load_signing_key`], [`auth::load_operator_keys`]): everything else here is a pure
//! function of its inputs and can be tested, fuzzed and benchmarked as such.

pub mod auth;
#[cfg(feature = "cli")]
pub mod cli;
pub mod graspable;
pub mod protocol;
