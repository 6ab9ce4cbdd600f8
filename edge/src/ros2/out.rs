//! `run --ros2-out`: the edge's grip candidates as ROS 2 messages on `rmw_zenoh` keys, so a ROS 2
//! crane controller (with `RMW_IMPLEMENTATION=rmw_zenoh_cpp`) can subscribe to them:
//!
//! - `/loggrip/<machine>/grip` (`geometry_msgs/msg/PoseStamped`): the proposed grip, when
//!   there is one;
//! - `/loggrip/<machine>/candidates` (`geometry_msgs/msg/PoseArray`): every candidate of the
//!   frame, the proposed one first.
//!
//! Poses are in the map (world) frame, `frame_id = "map"`, stamped with the frame's capture
//! time. Position: the grip point on the log's top surface. Orientation: x along the log's
//! axis, z as near world up as is square to it, y completing a right-handed frame; the grapple
//! closes along y. Each message carries `rmw_zenoh`'s attachment (sequence number, source
//! timestamp, publisher GID). These are candidates for an operator's approval, published for
//! display and planning; the crane moves only on the edge's own approved commands.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::msgs::{Header, Pose, PoseArray, PoseStamped};
use loggrip_common::protocol::edge_to_operator::{GripCandidate, GripCandidates};

/// `rmw_zenoh` type names and REP-2016 type hashes (unchanged since ROS 2 Iron).
pub const POSE_STAMPED_TYPE: &str = "geometry_msgs::msg::dds_::PoseStamped_";
pub const POSE_STAMPED_HASH: &str =
    "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8";
pub const POSE_ARRAY_TYPE: &str = "geometry_msgs::msg::dds_::PoseArray_";
pub const POSE_ARRAY_HASH: &str =
    "RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0";

/// A ROS 2 name chunk from a machine id: characters outside `[A-Za-z0-9_]` become `_`, and a
/// leading digit gets a `m` before it (ROS names may not start with one).
pub fn ros_name(id: &str) -> String {
    let mut s: String = id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.starts_with(|c: char| c.is_ascii_digit()) {
        s.insert(0, 'm');
    }
    s
}

/// The `rmw_zenoh` key of `topic` with its type and hash in `domain`.
pub fn key(domain: u32, topic: &str, type_name: &str, hash: &str) -> String {
    format!(
        "{domain}/{}/{type_name}/{hash}",
        topic.trim_start_matches('/')
    )
}

/// The grip of a candidate as a pose (see the module docs).
pub fn grip_pose(c: &GripCandidate) -> Pose {
    let axis = Vector3::from(c.axis_world);
    let x = if axis.norm() > 1e-9 {
        axis.normalize()
    } else {
        Vector3::x()
    };
    // z: world up made square to x (a vertical axis falls back to world y).
    let up = if x.z.abs() < 0.99 {
        Vector3::z()
    } else {
        Vector3::y()
    };
    let z = (up - x * x.dot(&up)).normalize();
    let y = z.cross(&x);
    let m = Matrix3::from_columns(&[x, y, z]);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    Pose {
        position: c.grip_surface_world_m,
        orientation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// The messages of one frame's candidates: every candidate (the proposed first) and the
/// proposed one alone.
pub fn messages(c: &GripCandidates) -> (PoseArray, Option<PoseStamped>) {
    let header = Header {
        stamp_ns: c.capture_time_ns,
        frame_id: "map".into(),
    };
    let proposed = c
        .proposed
        .and_then(|id| c.candidates.iter().find(|k| k.id == id));
    let mut poses: Vec<Pose> = proposed.into_iter().map(grip_pose).collect();
    poses.extend(
        c.candidates
            .iter()
            .filter(|k| Some(k.id) != c.proposed)
            .map(grip_pose),
    );
    let grip = proposed.map(|k| PoseStamped {
        header: header.clone(),
        pose: grip_pose(k),
    });
    (PoseArray { header, poses }, grip)
}

/// `rmw_zenoh`'s attachment: sequence number and source timestamp (ns since the Unix epoch),
/// little endian, then the GID's length (16) and the GID.
pub fn attachment(sequence: i64, timestamp_ns: i64, gid: &[u8; 16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(33);
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&timestamp_ns.to_le_bytes());
    out.push(16);
    out.extend_from_slice(gid);
    out
}

/// The two publishers of `run --ros2-out`.
pub struct Ros2Out {
    grip: zenoh::pubsub::Publisher<'static>,
    candidates: zenoh::pubsub::Publisher<'static>,
    gid: [u8; 16],
    sequence: i64,
}

impl Ros2Out {
    /// Declares `/loggrip/<machine>/grip` and `/loggrip/<machine>/candidates` in `domain`.
    pub async fn declare(
        session: &zenoh::Session,
        domain: u32,
        machine: &str,
    ) -> anyhow::Result<Self> {
        let name = ros_name(machine);
        let grip_key = key(
            domain,
            &format!("/loggrip/{name}/grip"),
            POSE_STAMPED_TYPE,
            POSE_STAMPED_HASH,
        );
        let candidates_key = key(
            domain,
            &format!("/loggrip/{name}/candidates"),
            POSE_ARRAY_TYPE,
            POSE_ARRAY_HASH,
        );
        let declare = |k: String| async move {
            session
                .declare_publisher(k.clone())
                .await
                .map_err(|e| anyhow::anyhow!("declaring the ROS 2 publisher {k}: {e}"))
        };
        let grip = declare(grip_key).await?;
        let candidates = declare(candidates_key).await?;
        // A publisher GID unique enough among this machine's runs.
        let seed = crate::sim::geometry::mix64(
            u64::from(std::process::id()) ^ loggrip_common::protocol::unix_now_ns() as u64,
        );
        let mut gid = [0u8; 16];
        gid[..8].copy_from_slice(&seed.to_le_bytes());
        gid[8..].copy_from_slice(&crate::sim::geometry::mix64(seed).to_le_bytes());
        Ok(Self {
            grip,
            candidates,
            gid,
            sequence: 0,
        })
    }

    /// Publishes one frame's candidates (and the proposed grip, when there is one).
    pub async fn publish(&mut self, c: &GripCandidates) -> anyhow::Result<()> {
        let (array, grip) = messages(c);
        let now = loggrip_common::protocol::unix_now_ns();
        self.sequence += 1;
        self.candidates
            .put(array.encode())
            .attachment(attachment(self.sequence, now, &self.gid))
            .await
            .map_err(|e| anyhow::anyhow!("publishing ROS 2 candidates: {e}"))?;
        if let Some(grip) = grip {
            self.sequence += 1;
            self.grip
                .put(grip.encode())
                .attachment(attachment(self.sequence, now, &self.gid))
                .await
                .map_err(|e| anyhow::anyhow!("publishing the ROS 2 grip: {e}"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    // The messages carry the candidate's numbers verbatim: exact float equality is the point.
    #![allow(clippy::float_cmp)]

    use super::*;
    use loggrip_common::protocol::edge_to_operator::{
        GraspClass, GraspConditions, GraspVerdict, GripMethod,
    };
    use loggrip_common::protocol::{CandidateId, TrackId};

    fn candidate(id: u32, axis: [f64; 3]) -> GripCandidate {
        GripCandidate {
            id: CandidateId(u64::from(id)),
            track_ids: vec![TrackId(u64::from(id))],
            method: GripMethod::Fused,
            grip_surface_world_m: [f64::from(id), 2.0, 0.3],
            grip_axis_world_m: None,
            axis_world: axis,
            range_m: 3.0,
            grasp: GraspVerdict {
                verdict: GraspClass::Graspable,
                conditions: GraspConditions::default(),
                probability: None,
            },
            uncertainty: None,
            ttl_ms: 2000,
        }
    }

    #[test]
    fn the_grip_pose_lies_along_the_log_with_z_up() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let p = grip_pose(&candidate(1, [s, s, 0.0]));
        let [x, y, z, w] = p.orientation_xyzw;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        assert!((q * Vector3::x() - Vector3::new(s, s, 0.0)).norm() < 1e-12);
        assert!((q * Vector3::z() - Vector3::z()).norm() < 1e-12);
        // A vertical axis still gives a proper rotation.
        let p = grip_pose(&candidate(1, [0.0, 0.0, 1.0]));
        let n: f64 = p.orientation_xyzw.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_proposed_candidate_comes_first_and_alone() {
        let c = GripCandidates {
            frame_id: 7,
            capture_time_ns: 1_500_000_000,
            candidates: vec![candidate(1, [1.0, 0.0, 0.0]), candidate(2, [0.0, 1.0, 0.0])],
            proposed: Some(CandidateId(2)),
        };
        let (array, grip) = messages(&c);
        assert_eq!(array.poses.len(), 2);
        assert_eq!(array.poses[0].position[0], 2.0);
        assert_eq!(array.header.frame_id, "map");
        let grip = grip.expect("a proposal");
        assert_eq!(grip.pose.position[0], 2.0);
        assert_eq!(grip.header.stamp_ns, 1_500_000_000);
        // Round trip through CDR.
        assert_eq!(PoseArray::decode(&array.encode()).unwrap(), array);
        let none = GripCandidates {
            proposed: None,
            ..c
        };
        assert!(messages(&none).1.is_none());
    }

    #[test]
    fn names_keys_and_attachments_follow_ros_and_rmw_zenoh() {
        assert_eq!(ros_name("edge-1"), "edge_1");
        assert_eq!(ros_name("7k"), "m7k");
        assert_eq!(
            key(
                0,
                "/loggrip/edge_1/grip",
                POSE_STAMPED_TYPE,
                POSE_STAMPED_HASH
            ),
            format!("0/loggrip/edge_1/grip/{POSE_STAMPED_TYPE}/{POSE_STAMPED_HASH}")
        );
        let a = attachment(3, 5, &[9; 16]);
        assert_eq!(a.len(), 33);
        assert_eq!(&a[..8], &3i64.to_le_bytes());
        assert_eq!(a[16], 16);
    }
}
