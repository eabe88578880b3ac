//! The `tracing` subscriber every stereonav binary installs: human-readable lines on stderr,
//! filtered by `RUST_LOG` (e.g. `RUST_LOG=stereonav=debug`, `RUST_LOG=warn`).

use tracing_subscriber::EnvFilter;

/// What is logged when `RUST_LOG` is unset or unreadable: what an operator needs (robots
/// connecting, frames rejected, calibration changes), without the libraries' chatter.
pub const DEFAULT_FILTER: &str =
    "info,zenoh=warn,zenoh_transport=warn,h2=warn,tower=warn,hyper=warn";

/// Installs the subscriber; a second call (tests running several binaries' code in one
/// process) keeps the first.
pub fn init() {
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER));
    // Colours only on a terminal: a log file or the journal gets plain text.
    let colours = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(colours)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
