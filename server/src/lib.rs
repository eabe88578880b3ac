//! The stereonav service: per-robot sessions over the perception pipeline
//! ([`sessions`]), served on gRPC ([`grpc`]), Zenoh ([`zenoh_transport`]) and REST
//! ([`rest`]) by [`serve::run`]; and the frame picture ([`picture`]) of `stereonav process
//! --picture` and the demo.
//!
//! The `stereonav` binary is this crate's command line. It links neither the robot agent
//! nor the simulator: the demo and the load generator are `stereonav-tools`.

pub mod draw;
pub mod files;
pub mod grpc;
pub mod metrics;
pub mod picture;
pub mod rest;
pub mod serve;
pub mod sessions;
pub mod summary;
pub mod zenoh_transport;

/// An error and its sources, each once, joined by ": " (what a client is told; logs and
/// the command line print the chain the same way).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let part = s.to_string();
        // An error that already prints its source (a library's) is not repeated.
        if !text.ends_with(&part) {
            text.push_str(": ");
            text.push_str(&part);
        }
        source = s.source();
    }
    text
}
