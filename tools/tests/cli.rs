//! `stereonav-tools` on the command line: bad arguments exit 2 with a message that names
//! what is wrong (the demo itself runs in the end-to-end tests, `tests/demo.rs`).

use std::process::Command;

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn tools() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stereonav-tools"))
}

#[test]
fn bad_arguments_exit_2_naming_what_is_wrong() -> TestResult {
    let out = tools().args(["load", "--robots", "0"]).output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("--robots must be 1 to 64"));
    let out = tools()
        .args(["demo", "--scene", "no-such-scene.toml", "--no-loop"])
        .output()?;
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8(out.stderr)?.contains("no-such-scene.toml"));
    // A goal with a negative coordinate is taken as a value, not as a flag.
    let out = tools()
        .args(["demo", "--scene", "no-such-scene.toml", "--goal", "-2,0.5"])
        .output()?;
    let err = String::from_utf8(out.stderr)?;
    assert!(err.contains("no-such-scene.toml"), "{err}");
    Ok(())
}
