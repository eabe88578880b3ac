//! stereonav's perception core: a pure, synchronous library of pipeline stages after
//! Burschka, Lee & Hager, "Stereo-Based Obstacle Avoidance in Indoor Environments with Active
//! Sensor Re-Calibration" (ICRA 2002).
//!
//! Stages, each a module with a `Config` and a struct built once with `new`:
//! [`stereo`] (dense disparity), [`ground`] (on-line re-calibration, paper 2.2–2.3),
//! [`floor`] (floor suppression and classification, paper 2.3 / Fig. 2), [`segment`]
//! (clusters in image and disparity space, paper 2.4–2.5), [`map`] (the occupancy grid,
//! paper 2.5.1), [`local_map`] (obstacle memory across frames), [`plan`] (the diffusion
//! planner, paper 2.5.2). [`pipeline`] runs them in order.

pub mod binning;
pub mod camera;
pub mod checks;
pub mod floor;
pub mod geometry;
pub mod ground;
pub mod image;
pub mod pipeline;
pub mod segment;
pub mod state;
pub mod stereo;

pub use pipeline::{FrameOutput, FrameReport, Pipeline, PipelineConfig, PipelineError};
pub mod local_map;
pub mod map;
pub mod plan;
