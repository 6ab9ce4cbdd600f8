//! Signed commands: who may command a machine, proved on every payload.
//!
//! Zenoh (and TLS under it) secures links, not payloads: anyone who can reach the router, or
//! any compromised peer, can put bytes on a machine's command key. So every command and
//! heartbeat an operator sends can be *signed* with the operator's ed25519 key, and the edge
//! holds an allow-list of operator public keys ([`OperatorKeys`]) and verifies every payload
//! (`verify_strict`) before any other check.
//!
//! # Wire format of a signed payload
//! ```text
//! version: u16 (varint, = PROTOCOL_VERSION) | kind: u8 = 10 (SIGNED_KIND)
//!   | public key: 32 bytes | signature: 64 bytes | inner payload: the rest
//! ```
//! The inner payload is an ordinary encoded envelope (a `Command` or an `OperatorHeartbeat`),
//! so its header (site, machine, operator epoch, sequence number) is inside what is signed: a
//! command signed for machine A and sent to B is refused by B's address check, a captured
//! command sent again by the replay window, an altered one by the signature. The signature is
//! over [`SIGNING_CONTEXT`] followed by the public key and the inner payload (the context keeps
//! a loggrip signature from meaning anything to another protocol that uses the same key).
//!
//! # Key files
//! - A **signing key** (secret, one per operator station): text, `operator <id>` and
//!   `ed25519-seed <64 hex>` lines, `#` comments. [`load_signing_key`] refuses a file that
//!   group or others can read (mode & 0o077 on Unix).
//! - An **allow-list** (on the edge): one operator per line, `<operator id> <public key, 64
//!   hex>`, `#` comments. [`load_operator_keys`] refuses a file that group or others can write
//!   (mode & 0o022): whoever can edit it can command the crane.
//!
//! This module is the one place in `loggrip-common` that reads files.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer, SigningKey, VerifyingKey};

use crate::protocol::{OperatorId, PROTOCOL_VERSION, ProtocolError, peek_kind};

/// The kind byte of a signed payload (after the version, like every message's kind).
pub const SIGNED_KIND: u8 = 10;

/// What a loggrip signature signs first: binds it to this use.
pub const SIGNING_CONTEXT: &[u8] = b"loggrip/v1/signed-payload\0";

const PUBLIC_KEY_LEN: usize = 32;
const SIGNATURE_LEN: usize = 64;

/// Why a payload did not prove who sent it. Each names what failed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("payload is not signed, and this edge accepts only signed payloads")]
    Unsigned,
    #[error("signed payload does not decode: {0}")]
    Header(ProtocolError),
    #[error("signed payload of protocol version {found}, this build speaks version {expected}")]
    WrongVersion { found: u16, expected: u16 },
    #[error("signed payload is {len} bytes, too short for a key, a signature and a message")]
    Truncated { len: usize },
    #[error("signed payload carries an invalid ed25519 public key")]
    BadKey,
    #[error("signature does not verify (the payload was altered or not signed by key {key})")]
    BadSignature { key: KeyFingerprint },
    #[error("key {key} is not on this edge's allow-list")]
    UnknownKey { key: KeyFingerprint },
    #[error("payload names operator {named}, but is signed with the key of {signer}")]
    SignerMismatch {
        signer: OperatorId,
        named: OperatorId,
    },
}

/// The first 8 bytes of a public key, in hex: enough to name a key in logs and replies.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct KeyFingerprint(pub [u8; 8]);

impl KeyFingerprint {
    pub fn of(key: &VerifyingKey) -> Self {
        let mut out = [0; 8];
        out.copy_from_slice(&key.as_bytes()[..8]);
        Self(out)
    }
}

impl fmt::Display for KeyFingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ed25519:{}", hex::encode(self.0))
    }
}

impl fmt::Debug for KeyFingerprint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// Whether `bytes` claims to be a signed payload (its kind byte is [`SIGNED_KIND`]).
pub fn is_signed(bytes: &[u8]) -> bool {
    matches!(peek_kind(bytes), Ok((_, SIGNED_KIND)))
}

/// Signs an encoded envelope: the bytes an operator puts on the wire.
pub fn sign(payload: &[u8], key: &SigningKey) -> Vec<u8> {
    let public = key.verifying_key();
    let mut out = postcard::to_stdvec(&PROTOCOL_VERSION).unwrap_or_else(|_| vec![1]);
    out.push(SIGNED_KIND);
    out.extend_from_slice(public.as_bytes());
    let signature = key.sign(&signed_message(public.as_bytes(), payload));
    out.extend_from_slice(&signature.to_bytes());
    out.extend_from_slice(payload);
    out
}

fn signed_message(public_key: &[u8], payload: &[u8]) -> Vec<u8> {
    let mut msg = Vec::with_capacity(SIGNING_CONTEXT.len() + public_key.len() + payload.len());
    msg.extend_from_slice(SIGNING_CONTEXT);
    msg.extend_from_slice(public_key);
    msg.extend_from_slice(payload);
    msg
}

/// A signed payload whose signature verified (by the key it names; whether that key may
/// command anything is [`OperatorKeys::authenticate`]'s question).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Verified<'a> {
    pub key: VerifyingKey,
    /// The inner, encoded envelope.
    pub payload: &'a [u8],
}

/// Checks the layout and the signature (`verify_strict`: no malleable or small-order keys).
pub fn verify(bytes: &[u8]) -> Result<Verified<'_>, AuthError> {
    let (version, kind) = peek_kind(bytes).map_err(AuthError::Header)?;
    if kind != SIGNED_KIND {
        return Err(AuthError::Unsigned);
    }
    if version != PROTOCOL_VERSION {
        return Err(AuthError::WrongVersion {
            found: version,
            expected: PROTOCOL_VERSION,
        });
    }
    // The version is a varint: 1 byte below 128 (checked equal to ours above).
    let header_len = postcard::to_stdvec(&version).map_or(1, |v| v.len()) + 1;
    let rest = bytes.get(header_len..).unwrap_or_default();
    if rest.len() <= PUBLIC_KEY_LEN + SIGNATURE_LEN {
        return Err(AuthError::Truncated { len: bytes.len() });
    }
    let (key_bytes, rest) = rest.split_at(PUBLIC_KEY_LEN);
    let (sig_bytes, payload) = rest.split_at(SIGNATURE_LEN);
    let key_array: [u8; PUBLIC_KEY_LEN] = key_bytes.try_into().map_err(|_| AuthError::BadKey)?;
    let sig_array: [u8; SIGNATURE_LEN] = sig_bytes
        .try_into()
        .map_err(|_| AuthError::Truncated { len: bytes.len() })?;
    let key = VerifyingKey::from_bytes(&key_array).map_err(|_| AuthError::BadKey)?;
    let signature = Signature::from_bytes(&sig_array);
    key.verify_strict(&signed_message(key_bytes, payload), &signature)
        .map_err(|_| AuthError::BadSignature {
            key: KeyFingerprint::of(&key),
        })?;
    Ok(Verified { key, payload })
}

/// What an edge learned from a payload that passed [`OperatorKeys::authenticate`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Authenticated<'a> {
    /// The operator whose key signed it; `None` when the edge runs without an allow-list.
    pub signer: Option<OperatorId>,
    /// The inner, encoded envelope, to decode as usual.
    pub payload: &'a [u8],
}

/// The edge's allow-list: the operators who may send it commands, by public key.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct OperatorKeys {
    by_key: BTreeMap<[u8; PUBLIC_KEY_LEN], (OperatorId, VerifyingKey)>,
}

impl OperatorKeys {
    /// An allow-list of these operators and keys. Fails if an operator or a key appears twice.
    pub fn new(
        entries: impl IntoIterator<Item = (OperatorId, VerifyingKey)>,
    ) -> Result<Self, KeyFileError> {
        let mut by_key = BTreeMap::new();
        let mut ids = std::collections::BTreeSet::new();
        for (line, (id, key)) in entries.into_iter().enumerate() {
            if !ids.insert(id.clone()) {
                return Err(KeyFileError::Parse {
                    path: PathBuf::new(),
                    line: line + 1,
                    detail: format!("operator {id} is listed twice"),
                });
            }
            if by_key.insert(*key.as_bytes(), (id, key)).is_some() {
                return Err(KeyFileError::Parse {
                    path: PathBuf::new(),
                    line: line + 1,
                    detail: format!("key {} is listed twice", KeyFingerprint::of(&key)),
                });
            }
        }
        Ok(Self { by_key })
    }

    /// Parses an allow-list file's text (see the module docs); `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, KeyFileError> {
        let mut entries = Vec::new();
        for (index, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or_default().trim();
            if line.is_empty() {
                continue;
            }
            let bad = |detail: String| KeyFileError::Parse {
                path: path.to_path_buf(),
                line: index + 1,
                detail,
            };
            let mut words = line.split_whitespace();
            let (Some(id), Some(key_hex), None) = (words.next(), words.next(), words.next()) else {
                return Err(bad(
                    "expected `<operator id> <public key, 64 hex digits>`".into()
                ));
            };
            let id = OperatorId::new(id).map_err(|e| bad(format!("operator id: {e}")))?;
            let key = parse_public_key(key_hex).map_err(bad)?;
            entries.push((id, key, index + 1));
        }
        let lines: Vec<usize> = entries.iter().map(|e| e.2).collect();
        Self::new(entries.into_iter().map(|(id, key, _)| (id, key))).map_err(|e| match e {
            KeyFileError::Parse { line, detail, .. } => KeyFileError::Parse {
                path: path.to_path_buf(),
                line: lines.get(line - 1).copied().unwrap_or(line),
                detail,
            },
            other => other,
        })
    }

    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }

    /// The operator a key belongs to.
    pub fn operator_of(&self, key: &VerifyingKey) -> Option<&OperatorId> {
        self.by_key.get(key.as_bytes()).map(|(id, _)| id)
    }

    /// The listed operators, in key order.
    pub fn operators(&self) -> impl Iterator<Item = &OperatorId> {
        self.by_key.values().map(|(id, _)| id)
    }

    /// Verifies a payload against the allow-list: signed, by a listed key, signature valid.
    /// The caller must then check that the decoded message names [`Authenticated::signer`]
    /// as its operator ([`check_signer`]).
    pub fn authenticate<'a>(&self, bytes: &'a [u8]) -> Result<Authenticated<'a>, AuthError> {
        let verified = verify(bytes)?;
        let signer = self
            .operator_of(&verified.key)
            .ok_or(AuthError::UnknownKey {
                key: KeyFingerprint::of(&verified.key),
            })?;
        Ok(Authenticated {
            signer: Some(signer.clone()),
            payload: verified.payload,
        })
    }
}

/// Authenticates a payload with an allow-list, or, without one (`None`: a development setup),
/// passes unsigned payloads through and checks the signature of signed ones (any key).
pub fn authenticate<'a>(
    keys: Option<&OperatorKeys>,
    bytes: &'a [u8],
) -> Result<Authenticated<'a>, AuthError> {
    match keys {
        Some(keys) => keys.authenticate(bytes),
        None if is_signed(bytes) => Ok(Authenticated {
            signer: None,
            payload: verify(bytes)?.payload,
        }),
        None => Ok(Authenticated {
            signer: None,
            payload: bytes,
        }),
    }
}

/// The decoded message must name the operator whose key signed it: a key lets its holder
/// speak as one operator only.
pub fn check_signer(signer: Option<&OperatorId>, named: &OperatorId) -> Result<(), AuthError> {
    match signer {
        Some(signer) if signer != named => Err(AuthError::SignerMismatch {
            signer: signer.clone(),
            named: named.clone(),
        }),
        _ => Ok(()),
    }
}

/// An operator's signing key and the id it signs as.
#[derive(Clone)]
pub struct SigningIdentity {
    pub operator: OperatorId,
    pub key: SigningKey,
}

impl fmt::Debug for SigningIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never the secret.
        f.debug_struct("SigningIdentity")
            .field("operator", &self.operator)
            .field("key", &KeyFingerprint::of(&self.key.verifying_key()))
            .finish()
    }
}

impl SigningIdentity {
    pub fn from_seed(operator: OperatorId, seed: [u8; 32]) -> Self {
        Self {
            operator,
            key: SigningKey::from_bytes(&seed),
        }
    }

    /// A new identity from the operating system's random source.
    pub fn generate(operator: OperatorId) -> Result<Self, KeyFileError> {
        use std::io::Read;
        let mut seed = [0u8; 32];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut seed))
            .map_err(|e| KeyFileError::Io {
                path: PathBuf::from("/dev/urandom"),
                detail: e.to_string(),
            })?;
        Ok(Self::from_seed(operator, seed))
    }

    pub fn public_key(&self) -> VerifyingKey {
        self.key.verifying_key()
    }

    /// The key file's text (secret: write it with mode 0600).
    pub fn to_key_file(&self) -> String {
        format!(
            "# loggrip operator signing key (ed25519). SECRET: keep it mode 0600, never copy it\n\
             # to an edge; the edge's allow-list takes the public line printed by `keygen`.\n\
             operator {}\ned25519-seed {}\n",
            self.operator,
            hex::encode(self.key.to_bytes())
        )
    }

    /// The allow-list line for this identity.
    pub fn allow_list_line(&self) -> String {
        format!(
            "{} {}",
            self.operator,
            hex::encode(self.public_key().as_bytes())
        )
    }

    /// Parses a key file's text; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, KeyFileError> {
        let mut operator = None;
        let mut seed = None;
        for (index, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or_default().trim();
            if line.is_empty() {
                continue;
            }
            let bad = |detail: String| KeyFileError::Parse {
                path: path.to_path_buf(),
                line: index + 1,
                detail,
            };
            match line.split_once(char::is_whitespace) {
                Some(("operator", id)) => {
                    operator = Some(
                        OperatorId::new(id.trim()).map_err(|e| bad(format!("operator: {e}")))?,
                    );
                }
                Some(("ed25519-seed", hex_seed)) => {
                    seed = Some(parse_32(hex_seed.trim()).map_err(bad)?);
                }
                _ => {
                    return Err(bad(
                        "expected `operator <id>` or `ed25519-seed <64 hex digits>`".into(),
                    ));
                }
            }
        }
        let missing = |what: &str| KeyFileError::Parse {
            path: path.to_path_buf(),
            line: 0,
            detail: format!("no `{what}` line"),
        };
        Ok(Self::from_seed(
            operator.ok_or_else(|| missing("operator"))?,
            seed.ok_or_else(|| missing("ed25519-seed"))?,
        ))
    }
}

fn parse_32(text: &str) -> Result<[u8; 32], String> {
    let bytes = hex::decode(text).map_err(|e| format!("not hex: {e}"))?;
    bytes
        .try_into()
        .map_err(|b: Vec<u8>| format!("{} bytes, expected 32", b.len()))
}

/// Parses a public key written as 64 hex digits.
pub fn parse_public_key(text: &str) -> Result<VerifyingKey, String> {
    let bytes = parse_32(text)?;
    VerifyingKey::from_bytes(&bytes).map_err(|_| "not a valid ed25519 public key".to_string())
}

/// Why a key file could not be used.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyFileError {
    #[error("{}: {detail}", path.display())]
    Io { path: PathBuf, detail: String },
    #[error(
        "{}: mode {mode:04o} lets {who}; run `chmod {fix} {}`",
        path.display(),
        path.display()
    )]
    Permissions {
        path: PathBuf,
        mode: u32,
        who: &'static str,
        fix: &'static str,
    },
    #[error("{}:{line}: {detail}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        detail: String,
    },
}

/// What a key file's mode may allow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Secrecy {
    /// A secret key: nobody but the owner may read it (mode & 0o077 == 0).
    Secret,
    /// An allow-list: nobody but the owner may change it (mode & 0o022 == 0).
    OwnerWritable,
}

/// Checks a file's permission bits against what it holds (pure: the mode is an argument).
pub fn check_mode(path: &Path, mode: u32, secrecy: Secrecy) -> Result<(), KeyFileError> {
    let (mask, who, fix) = match secrecy {
        Secrecy::Secret => (0o077, "group or others read it", "600"),
        Secrecy::OwnerWritable => (0o022, "group or others change it", "644"),
    };
    if mode & mask == 0 {
        Ok(())
    } else {
        Err(KeyFileError::Permissions {
            path: path.to_path_buf(),
            mode: mode & 0o7777,
            who,
            fix,
        })
    }
}

fn read_checked(path: &Path, secrecy: Secrecy) -> Result<String, KeyFileError> {
    let io = |e: std::io::Error| KeyFileError::Io {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        check_mode(path, meta.permissions().mode(), secrecy)?;
    }
    #[cfg(not(unix))]
    let _ = (&meta, secrecy);
    if meta.len() > 1 << 20 {
        return Err(KeyFileError::Io {
            path: path.to_path_buf(),
            detail: format!("{} bytes: not a key file", meta.len()),
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

/// Reads an operator's signing key, refusing a file that group or others can read.
pub fn load_signing_key(path: &Path) -> Result<SigningIdentity, KeyFileError> {
    SigningIdentity::parse(&read_checked(path, Secrecy::Secret)?, path)
}

/// Reads an edge's allow-list, refusing a file that group or others can change.
pub fn load_operator_keys(path: &Path) -> Result<OperatorKeys, KeyFileError> {
    OperatorKeys::parse(&read_checked(path, Secrecy::OwnerWritable)?, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity(name: &str, seed: u8) -> SigningIdentity {
        SigningIdentity::from_seed(OperatorId::new(name).expect("id"), [seed; 32])
    }

    #[test]
    fn signed_payload_verifies_and_returns_the_inner_bytes() {
        let alice = identity("alice", 1);
        let signed = sign(b"\x01\x05inner", &alice.key);
        assert!(is_signed(&signed));
        let v = verify(&signed).expect("verifies");
        assert_eq!(v.payload, b"\x01\x05inner");
        assert_eq!(v.key, alice.public_key());
    }

    #[test]
    fn every_flipped_bit_is_refused() {
        let alice = identity("alice", 1);
        let signed = sign(b"\x01\x05inner payload", &alice.key);
        for i in 0..signed.len() {
            for bit in 0..8 {
                let mut bad = signed.clone();
                bad[i] ^= 1 << bit;
                assert!(verify(&bad).is_err(), "byte {i} bit {bit} accepted");
            }
        }
    }

    #[test]
    fn truncations_are_typed_errors() {
        let alice = identity("alice", 1);
        let signed = sign(b"\x01\x05x", &alice.key);
        for len in 0..signed.len() {
            assert!(verify(&signed[..len]).is_err(), "length {len} accepted");
        }
        assert_eq!(verify(b"\x01\x05abc"), Err(AuthError::Unsigned));
        assert!(matches!(
            verify(&signed[..40]),
            Err(AuthError::Truncated { .. })
        ));
    }

    #[test]
    fn allow_list_names_the_signer_and_refuses_strangers() {
        let alice = identity("alice", 1);
        let mallory = identity("mallory", 2);
        let keys = OperatorKeys::new([(alice.operator.clone(), alice.public_key())]).expect("ok");
        let signed = sign(b"\x01\x05x", &alice.key);
        let ok = keys.authenticate(&signed).expect("alice is listed");
        assert_eq!(ok.signer.as_ref(), Some(&alice.operator));
        assert!(matches!(
            keys.authenticate(&sign(b"\x01\x05x", &mallory.key)),
            Err(AuthError::UnknownKey { .. })
        ));
        assert_eq!(keys.authenticate(b"\x01\x05x"), Err(AuthError::Unsigned));
        assert_eq!(
            check_signer(ok.signer.as_ref(), &mallory.operator),
            Err(AuthError::SignerMismatch {
                signer: alice.operator.clone(),
                named: mallory.operator.clone(),
            })
        );
        assert_eq!(check_signer(ok.signer.as_ref(), &alice.operator), Ok(()));
    }

    #[test]
    fn without_an_allow_list_unsigned_passes_and_signatures_still_count() {
        assert_eq!(
            authenticate(None, b"\x01\x05x").expect("dev mode").payload,
            b"\x01\x05x"
        );
        let mut signed = sign(b"\x01\x05x", &identity("a", 3).key);
        let last = signed.len() - 1;
        signed[last] ^= 1;
        assert!(matches!(
            authenticate(None, &signed),
            Err(AuthError::BadSignature { .. })
        ));
    }

    #[test]
    fn key_files_round_trip_and_report_lines() {
        let alice = identity("alice", 7);
        let parsed =
            SigningIdentity::parse(&alice.to_key_file(), Path::new("k")).expect("round trip");
        assert_eq!(parsed.key.to_bytes(), alice.key.to_bytes());
        assert_eq!(parsed.operator, alice.operator);
        let list = format!(
            "# site allow-list\n{}\n\n{}  # night shift\n",
            alice.allow_list_line(),
            identity("bob", 8).allow_list_line()
        );
        let keys = OperatorKeys::parse(&list, Path::new("ops")).expect("parses");
        assert_eq!(keys.len(), 2);
        let err = OperatorKeys::parse("alice 00zz\n", Path::new("ops")).expect_err("bad hex");
        assert!(matches!(err, KeyFileError::Parse { line: 1, .. }), "{err}");
        let dup = format!("{}\n{}\n", alice.allow_list_line(), alice.allow_list_line());
        let err = OperatorKeys::parse(&dup, Path::new("ops")).expect_err("duplicate");
        assert!(matches!(err, KeyFileError::Parse { line: 2, .. }), "{err}");
        assert!(format!("{alice:?}").contains("ed25519:"));
        assert!(!format!("{alice:?}").contains(&hex::encode(alice.key.to_bytes())));
    }

    #[test]
    fn modes_are_checked_for_what_the_file_holds() {
        let p = Path::new("k");
        assert!(check_mode(p, 0o100_600, Secrecy::Secret).is_ok());
        assert!(check_mode(p, 0o100_400, Secrecy::Secret).is_ok());
        assert!(matches!(
            check_mode(p, 0o100_640, Secrecy::Secret),
            Err(KeyFileError::Permissions { mode: 0o640, .. })
        ));
        assert!(check_mode(p, 0o100_644, Secrecy::OwnerWritable).is_ok());
        assert!(check_mode(p, 0o100_664, Secrecy::OwnerWritable).is_err());
        assert!(check_mode(p, 0o100_646, Secrecy::OwnerWritable).is_err());
    }
}
