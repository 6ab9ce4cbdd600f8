//! ROS 2 without a ROS installation.
//!
//! Plain data in, plain data out (testable without a network): the CDR wire format ([`cdr`]),
//! the messages the edge reads and writes ([`msgs`]), their conversion into frame parts with
//! the optical and body frame conventions ([`convert`]), the matching of colour, depth and pose
//! streams by stamp ([`sync`]) and the assembly of frames from topics ([`assemble`]), the
//! source options ([`spec`]), the candidates as ROS 2 poses ([`out`]).
//!
//! Sources: a ROS 2 bag in MCAP ([`bag`], `--source mcap:FILE`) and live topics over Zenoh as
//! `rmw_zenoh` carries them ([`live`], `--source ros2:`). docs/ros2.md tells how to run the edge
//! beside a ZED2i and its ROS 2 wrapper.

pub mod assemble;
pub mod bag;
pub mod cdr;
pub mod convert;
pub mod live;
pub mod msgs;
pub mod out;
pub mod spec;
pub mod sync;
