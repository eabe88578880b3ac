//! What the stereonav service (`stereonav`), the robot agent (`stereonav-agent`) and the
//! developer tools share, below all of them: how a Zenoh session is opened and which key
//! expressions carry what, the command-line helpers, and the logging set-up every binary
//! installs.

pub mod cli;
pub mod logging;
pub mod signal;
pub mod zenoh_link;
