//! The agent's command line: clear errors, exit status 2, before anything moves.

use std::process::Command;

fn agent() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stereonav-agent"))
}

#[test]
fn bad_arguments_are_clear_errors() -> Result<(), Box<dyn std::error::Error>> {
    // Neither transport.
    let out = agent().args(["--sim-scene", "x.toml"]).output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("--server"));
    // A frames directory that does not exist.
    let out = agent()
        .args([
            "--server",
            "http://127.0.0.1:1",
            "--frames",
            "/nonexistent/frames",
        ])
        .args(["--ros2-base", "tcp/127.0.0.1:1"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr)?;
    assert!(err.contains("/nonexistent/frames/camera.json"), "{err}");
    // A scene that is not there.
    let out = agent()
        .args([
            "--server",
            "http://127.0.0.1:1",
            "--sim-scene",
            "/nonexistent.toml",
        ])
        .args(["--goal", "1,0"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("/nonexistent.toml"));
    // A malformed goal.
    let out = agent()
        .args(["--server", "http://127.0.0.1:1", "--sim-scene", "x.toml"])
        .args(["--goal", "1;0"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("X,Y"));
    Ok(())
}
