//! The command verifier: arbitrary bytes, and mutations of a real signed command, through the
//! edge's first check (`auth::authenticate` against an allow-list, then the decode, then the
//! signer check). It must return a typed error or a command; a panic is a bug. And it must never
//! accept a payload whose signature is not by a listed key over exactly the inner bytes: any
//! accepted payload is re-verified here by an independent path (`auth::verify` + the key
//! lookup + re-signing the inner bytes with the listed key and comparing).
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use loggrip_common::auth::{self, OperatorKeys, SigningIdentity};
use loggrip_common::protocol::operator_to_edge::{Command, OperatorHeartbeat};
use loggrip_common::protocol::{OperatorId, decode};

fn listed() -> &'static (SigningIdentity, OperatorKeys) {
    static LISTED: OnceLock<(SigningIdentity, OperatorKeys)> = OnceLock::new();
    LISTED.get_or_init(|| {
        let anna = SigningIdentity::from_seed(OperatorId::new("anna").expect("id"), [7; 32]);
        let keys = OperatorKeys::new([(anna.operator.clone(), anna.public_key())]).expect("list");
        (anna, keys)
    })
}

fuzz_target!(|data: &[u8]| {
    let (anna, keys) = listed();
    for bytes in [data.to_vec(), auth::sign(data, &anna.key)] {
        let Ok(authenticated) = keys.authenticate(&bytes) else {
            continue;
        };
        // Accepted: it must be anna's signature over exactly these inner bytes (ed25519
        // signatures are deterministic, so re-signing gives the same bytes).
        assert_eq!(authenticated.signer.as_ref(), Some(&anna.operator));
        assert_eq!(auth::sign(authenticated.payload, &anna.key), bytes);
        if let Ok(command) = decode::<Command>(authenticated.payload) {
            let _ = auth::check_signer(authenticated.signer.as_ref(), &command.body.operator);
        }
        if let Ok(heartbeat) = decode::<OperatorHeartbeat>(authenticated.payload) {
            let _ = auth::check_signer(authenticated.signer.as_ref(), &heartbeat.body.operator);
        }
    }
    // Without an allow-list (development) the same must hold for what claims to be signed.
    if let Ok(authenticated) = auth::authenticate(None, data) {
        if auth::is_signed(data) {
            assert!(auth::verify(data).is_ok());
        } else {
            assert_eq!(authenticated.payload, data);
        }
    }
});
