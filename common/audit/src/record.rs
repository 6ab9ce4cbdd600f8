//! One record: its hash, its reference (`seq` + hash), and the line format (encode and parse).

use std::fmt;
use std::num::ParseIntError;
use std::str::FromStr;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::de::IgnoredAny;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::AuditError;

/// The domain separator hashed before every record's JSON text. The `v1` is the file format.
pub(crate) const DOMAIN: &[u8] = b"loggrip-audit-v1\n";

/// The longest line the writer writes and the verifier accepts, the `\n` included.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// The deepest nesting of arrays and objects accepted in a record body.
///
/// Bounded so that serialising a caller's value can never exhaust the stack.
pub const MAX_BODY_DEPTH: usize = 64;

/// The file format number written into every `open` record's body (`"format": 1`).
pub const FORMAT: u64 = 1;

/// Hex digits of the hash at the start of every line.
pub(crate) const HASH_HEX_LEN: usize = 64;

/// The SHA-256 of one record: over `loggrip-audit-v1\n` followed by the record's JSON text as written.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct RecordHash([u8; 32]);

impl RecordHash {
    /// The `prev` of the first record of a file: 64 zeros in hex.
    pub const ZERO: Self = Self([0; 32]);

    /// The hash of a record whose JSON text is `json`.
    pub fn of_json(json: &[u8]) -> Self {
        let mut hasher = Sha256::new();
        hasher.update(DOMAIN);
        hasher.update(json);
        Self(hasher.finalize().into())
    }

    pub fn from_bytes(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// 64 lower-case hex digits, as in the file.
    pub fn to_hex(&self) -> String {
        hex::encode(self.0)
    }

    /// The first 16 hex digits, for messages.
    pub fn short(&self) -> String {
        hex::encode(&self.0[..8])
    }
}

impl fmt::Display for RecordHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_hex())
    }
}

impl fmt::Debug for RecordHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RecordHash({})", self.to_hex())
    }
}

impl FromStr for RecordHash {
    type Err = ParseHeadError;

    /// 64 hex digits (either case: this parses what a person typed, not a log line).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut bytes = [0; 32];
        hex::decode_to_slice(s.trim(), &mut bytes).map_err(|_| ParseHeadError::Hash)?;
        Ok(Self(bytes))
    }
}

/// A record by its sequence number and hash: what [`crate::AuditLog::append`] returns and what a
/// head anchored elsewhere holds. Displays and parses as `SEQ:HASH` (e.g. for `--expect-head`).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct RecordRef {
    pub seq: u64,
    pub hash: RecordHash,
}

impl fmt::Display for RecordRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.seq, self.hash)
    }
}

impl FromStr for RecordRef {
    type Err = ParseHeadError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (seq, hash) = s.trim().split_once(':').ok_or(ParseHeadError::Format)?;
        Ok(Self {
            seq: seq.parse().map_err(ParseHeadError::Seq)?,
            hash: hash.parse()?,
        })
    }
}

/// Why a `SEQ:HASH` head (or a hash) did not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseHeadError {
    #[error("expected SEQ:HASH (a record number, a colon, 64 hex digits)")]
    Format,
    #[error("bad record number: {0}")]
    Seq(ParseIntError),
    #[error("bad hash: expected 64 hex digits")]
    Hash,
}

/// The JSON object of a record as the writer writes it: the field order is the format's.
#[derive(Serialize)]
struct RecordOut<'a> {
    seq: u64,
    prev: &'a str,
    time_unix_ns: i64,
    kind: &'a str,
    body: &'a serde_json::Value,
}

/// The JSON object of a record as the verifier reads it. The body is checked to be JSON and
/// skipped; nothing is re-serialised (the hash covers the bytes as written).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordIn {
    seq: u64,
    prev: String,
    #[serde(rename = "time_unix_ns")]
    _time_unix_ns: i64,
    kind: String,
    #[serde(rename = "body")]
    _body: IgnoredAny,
}

/// A complete line taken apart (without judging its place in the chain).
#[derive(Debug)]
pub(crate) struct ParsedLine {
    /// The hash the line claims (its first 64 hex digits).
    pub claimed: RecordHash,
    /// The hash of the line's JSON text.
    pub computed: RecordHash,
    pub seq: u64,
    /// As found: compared as text to the previous record's hash in lower-case hex.
    pub prev: String,
    pub kind: String,
}

fn is_lower_hex(b: u8) -> bool {
    b.is_ascii_digit() || (b'a'..=b'f').contains(&b)
}

/// Takes a complete line (without its `\n`) apart. `Err` says why it is not a record.
pub(crate) fn parse_line(line: &[u8]) -> Result<ParsedLine, String> {
    if line.len() < HASH_HEX_LEN + 2 {
        return Err(format!("{} bytes: too short for a record", line.len()));
    }
    let (hash_hex, rest) = line.split_at(HASH_HEX_LEN);
    if !hash_hex.iter().copied().all(is_lower_hex) {
        return Err("does not start with 64 lower-case hex digits".to_owned());
    }
    let Some((&b' ', json)) = rest.split_first() else {
        return Err("no space after the hash".to_owned());
    };
    let mut claimed = [0; 32];
    hex::decode_to_slice(hash_hex, &mut claimed).map_err(|e| format!("hash: {e}"))?;
    let record: RecordIn = serde_json::from_slice(json).map_err(|e| format!("record JSON: {e}"))?;
    Ok(ParsedLine {
        claimed: RecordHash(claimed),
        computed: RecordHash::of_json(json),
        seq: record.seq,
        prev: record.prev,
        kind: record.kind,
    })
}

/// Whether a final line without `\n` could be the start of a line the writer wrote: lower-case
/// hex, then a space, then `{`, as far as it goes. Anything else is not a torn write.
pub(crate) fn is_plausible_prefix(partial: &[u8]) -> bool {
    partial.iter().enumerate().all(|(i, &b)| match i {
        i if i < HASH_HEX_LEN => is_lower_hex(b),
        HASH_HEX_LEN => b == b' ',
        i if i == HASH_HEX_LEN + 1 => b == b'{',
        _ => b != b'\n',
    })
}

fn depth_within(value: &serde_json::Value, budget: usize) -> bool {
    match value {
        serde_json::Value::Array(items) => {
            budget > 0 && items.iter().all(|v| depth_within(v, budget - 1))
        }
        serde_json::Value::Object(map) => {
            budget > 0 && map.values().all(|v| depth_within(v, budget - 1))
        }
        _ => true,
    }
}

/// Wall-clock time in nanoseconds since the Unix epoch (negative before it; saturating).
fn now_unix_ns() -> i64 {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(since) => i64::try_from(since.as_nanos()).unwrap_or(i64::MAX),
        Err(before) => i64::try_from(before.duration().as_nanos()).map_or(i64::MIN, |ns| -ns),
    }
}

/// One complete line (hash, space, JSON, `\n`) for a record, and the record's hash.
pub(crate) fn encode_line(
    seq: u64,
    prev: &RecordHash,
    kind: &str,
    body: &serde_json::Value,
) -> Result<(Vec<u8>, RecordHash), AuditError> {
    if !depth_within(body, MAX_BODY_DEPTH) {
        return Err(AuditError::BodyTooDeep {
            max: MAX_BODY_DEPTH,
        });
    }
    let prev_hex = prev.to_hex();
    let json = serde_json::to_vec(&RecordOut {
        seq,
        prev: &prev_hex,
        time_unix_ns: now_unix_ns(),
        kind,
        body,
    })
    .map_err(AuditError::Serialize)?;
    let bytes = HASH_HEX_LEN + 1 + json.len() + 1;
    if bytes > MAX_LINE_BYTES {
        return Err(AuditError::RecordTooLarge {
            bytes,
            max: MAX_LINE_BYTES,
        });
    }
    let hash = RecordHash::of_json(&json);
    let mut line = Vec::with_capacity(bytes);
    line.extend_from_slice(hash.to_hex().as_bytes());
    line.push(b' ');
    line.extend_from_slice(&json);
    line.push(b'\n');
    Ok((line, hash))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoded_line_parses_back_with_matching_hash() {
        let body = serde_json::json!({"text": "line\nbreak", "n": [1, 2.5, null]});
        let (line, hash) = encode_line(3, &RecordHash::ZERO, "command", &body).expect("encodes");
        assert_eq!(line.last(), Some(&b'\n'));
        assert!(
            !line[..line.len() - 1].contains(&b'\n'),
            "a newline in a body must be escaped"
        );
        let parsed = parse_line(&line[..line.len() - 1]).expect("parses");
        assert_eq!(parsed.claimed, hash);
        assert_eq!(parsed.computed, hash);
        assert_eq!(parsed.seq, 3);
        assert_eq!(parsed.prev, "0".repeat(64));
        assert_eq!(parsed.kind, "command");
        let json = &line[65..line.len() - 1];
        assert!(
            json.starts_with(br#"{"seq":3,"prev":""#),
            "field order is the format's"
        );
    }

    #[test]
    fn too_deep_body_is_refused() {
        let mut body = serde_json::json!(1);
        for _ in 0..=MAX_BODY_DEPTH {
            body = serde_json::json!([body]);
        }
        assert!(matches!(
            encode_line(0, &RecordHash::ZERO, "x", &body),
            Err(AuditError::BodyTooDeep { .. })
        ));
    }

    #[test]
    fn head_parses_from_seq_colon_hash() {
        let head = RecordRef {
            seq: 42,
            hash: RecordHash::of_json(b"{}"),
        };
        assert_eq!(head.to_string().parse::<RecordRef>(), Ok(head));
        assert_eq!("42".parse::<RecordRef>(), Err(ParseHeadError::Format));
        assert_eq!("42:abc".parse::<RecordRef>(), Err(ParseHeadError::Hash));
    }
}
