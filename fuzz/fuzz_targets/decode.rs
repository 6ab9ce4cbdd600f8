//! Feeds arbitrary bytes to the protocol decoder for every message kind. The decoder must
//! return a message or an error: a panic, an abort or an out-of-memory is a bug. A payload that
//! decodes must encode again, and decode to the same message (postcard accepts some non-minimal
//! varints, so the bytes themselves may differ).
#![no_main]

use libfuzzer_sys::fuzz_target;
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, Detections, EdgeEvent, EdgeStatus, GripCandidates, LogCloud,
};
use loggrip_common::protocol::operator_to_edge::{Command, CommandReply, OperatorHeartbeat};
use loggrip_common::protocol::{WireMessage, decode, encode};

fn check<M: WireMessage + PartialEq + std::fmt::Debug>(data: &[u8]) {
    if let Ok(envelope) = decode::<M>(data) {
        let bytes = encode(&envelope).expect("a decoded message encodes");
        let again = decode::<M>(&bytes).expect("a re-encoded message decodes");
        assert_eq!(
            again, envelope,
            "decode -> encode -> decode changed the message"
        );
    }
}

fuzz_target!(|data: &[u8]| {
    check::<EdgeStatus>(data);
    check::<Detections>(data);
    check::<GripCandidates>(data);
    check::<EdgeEvent>(data);
    check::<Command>(data);
    check::<CommandReply>(data);
    check::<OperatorHeartbeat>(data);
    check::<CameraFrame>(data);
    check::<LogCloud>(data);
});
