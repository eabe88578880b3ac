//! `stereonav-agent`: the robot-side agent. It takes stereo pairs from a source, streams
//! them to `stereonav serve`, and drives the base along the planned paths, safely.

pub mod agent;
pub mod base;
pub mod cdr;
pub mod follow;
pub mod frames;
pub mod replay;
pub mod ros2;
pub mod ros2_out;
pub mod transport;
