//! Identifiers and small value types shared by both directions of the protocol.

use serde::{Deserialize, Serialize};

/// Longest site, machine or operator id we accept (bytes).
pub const MAX_ID_LEN: usize = 64;

/// Why an identifier was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    #[error("{what} id is empty")]
    Empty { what: &'static str },
    #[error("{what} id is {len} bytes long, the limit is {MAX_ID_LEN}")]
    TooLong { what: &'static str, len: usize },
    #[error(
        "{what} id {id:?} contains {ch:?}; allowed are ASCII letters, digits, '-' and '_'{extra}"
    )]
    BadChar {
        what: &'static str,
        id: String,
        ch: char,
        extra: &'static str,
    },
}

fn check_id(what: &'static str, id: &str, extra_chars: &'static str) -> Result<(), IdError> {
    if id.is_empty() {
        return Err(IdError::Empty { what });
    }
    if id.len() > MAX_ID_LEN {
        return Err(IdError::TooLong {
            what,
            len: id.len(),
        });
    }
    if let Some(ch) = id.chars().find(|c| {
        !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_' || extra_chars.contains(*c))
    }) {
        let extra = if extra_chars.is_empty() {
            ""
        } else {
            " (and '.', '@')"
        };
        return Err(IdError::BadChar {
            what,
            id: id.chars().take(MAX_ID_LEN).collect(),
            ch,
            extra,
        });
    }
    Ok(())
}

macro_rules! string_id {
    ($(#[$doc:meta])* $name:ident, $what:literal, $extra:literal) => {
        $(#[$doc])*
        ///
        /// Always valid once constructed: [`Self::new`] checks it, and decoding re-checks it
        /// (see [`crate::protocol::decode`]).
        #[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        pub struct $name(String);

        impl $name {
            /// Checks and wraps an id.
            pub fn new(id: impl Into<String>) -> Result<Self, IdError> {
                let id = id.into();
                check_id($what, &id, $extra)?;
                Ok(Self(id))
            }

            /// The id as text.
            pub fn as_str(&self) -> &str {
                &self.0
            }

            pub(crate) fn check(&self) -> Result<(), IdError> {
                check_id($what, &self.0, $extra)
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::new(s)
            }
        }
    };
}

string_id!(
    /// A site (a logging area, a landing): the first level of every key expression.
    SiteId,
    "site",
    ""
);
string_id!(
    /// One machine (forwarder, loader) at a site: the second level of every key expression.
    MachineId,
    "machine",
    ""
);
string_id!(
    /// An operator (a person at a teleoperation station), e.g. `anna@cabin-2`.
    OperatorId,
    "operator",
    ".@"
);

/// Random number chosen by each process when it starts. A receiver that sees a new epoch knows
/// the sender restarted (its sequence numbers start again, its candidates are gone).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct SessionEpoch(pub u64);

impl std::fmt::Display for SessionEpoch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

/// A tracked log, stable across frames for as long as the tracker keeps it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TrackId(pub u64);

/// A grip candidate; unique within one edge session epoch, never reused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct CandidateId(pub u64);

impl std::fmt::Display for TrackId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "T{}", self.0)
    }
}

impl std::fmt::Display for CandidateId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "C{}", self.0)
    }
}

/// A rigid transform `target_from_source` (metres, unit quaternion). The field that holds it
/// names the frames, e.g. `world_from_camera`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub translation_m: [f64; 3],
    /// Unit quaternion as `[x, y, z, w]` (the TUM and ROS order).
    pub rotation_xyzw: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Self = Self {
        translation_m: [0.0; 3],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    /// The pose as an isometry; the quaternion is re-normalised.
    pub fn to_isometry(&self) -> nalgebra::Isometry3<f64> {
        let [x, y, z, w] = self.rotation_xyzw;
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let [tx, ty, tz] = self.translation_m;
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(tx, ty, tz), q)
    }

    /// Describes an isometry on the wire.
    pub fn from_isometry(iso: &nalgebra::Isometry3<f64>) -> Self {
        let q = iso.rotation.quaternion();
        Self {
            translation_m: [iso.translation.x, iso.translation.y, iso.translation.z],
            rotation_xyzw: [q.i, q.j, q.k, q.w],
        }
    }

    /// `None` when every number is finite and the quaternion has unit length (within 1e-3);
    /// otherwise what is wrong.
    pub fn problem(&self) -> Option<&'static str> {
        if !self.translation_m.iter().all(|v| v.is_finite()) {
            return Some("translation is not finite");
        }
        if !self.rotation_xyzw.iter().all(|v| v.is_finite()) {
            return Some("rotation is not finite");
        }
        let norm = self.rotation_xyzw.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Some("rotation quaternion is not of unit length");
        }
        None
    }
}

/// An axis-aligned box in image pixels, corners inclusive: `u` right, `v` down.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxPx {
    pub u_min: u32,
    pub v_min: u32,
    pub u_max: u32,
    pub v_max: u32,
}

impl BoxPx {
    /// Width in pixels (at least 1 for a valid box).
    pub fn width(&self) -> u32 {
        self.u_max.saturating_sub(self.u_min).saturating_add(1)
    }

    /// Height in pixels (at least 1 for a valid box).
    pub fn height(&self) -> u32 {
        self.v_max.saturating_sub(self.v_min).saturating_add(1)
    }

    /// Pixel count of the box, as u64 so that no u32 box can overflow it.
    pub fn area_px(&self) -> u64 {
        u64::from(self.width()) * u64::from(self.height())
    }

    /// Whether the corners are ordered and the box lies inside a `width x height` image.
    pub fn fits(&self, width: u32, height: u32) -> bool {
        self.u_min <= self.u_max
            && self.v_min <= self.v_max
            && self.u_max < width
            && self.v_max < height
    }
}
