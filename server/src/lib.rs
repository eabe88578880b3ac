//! The stereonav service: per-robot sessions over the perception pipeline
//! ([`sessions`]), served on gRPC ([`grpc`]), Zenoh ([`zenoh_transport`]) and REST
//! ([`rest`], with the web [`console`]) by [`serve::run`]; and the frame picture ([`picture`]) of `stereonav process
//! --picture` and the demo.
//!
//! The `stereonav` binary is this crate's command line. It links neither the robot agent
//! nor the simulator: the demo and the load generator are `stereonav-tools`.

pub mod auth;
pub mod certs;
pub mod console;
pub mod draw;
pub mod files;
pub mod fleet;
pub mod foxglove_live;
pub mod foxglove_view;
pub mod grpc;
pub mod metrics;
pub mod picture;
pub mod record;
pub mod replay;
pub mod rest;
pub mod serve;
pub mod sessions;
pub mod state_dir;
pub mod summary;
pub mod tls;
pub mod zenoh_transport;

pub use stereonav_common::cli::error_chain;

/// Now, nanoseconds since the Unix epoch (0 for a clock before it).
pub fn now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// Locks `m`; a poisoned lock (a thread panicked holding it, a worker mid-frame) still gives
/// its data, consistent enough to report and to carry on with.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
