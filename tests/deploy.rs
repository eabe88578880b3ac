//! `deploy/` against the binaries: every flag its systemd units and Dockerfile pass is one
//! the commands take, the files they name are the ones `stereonav certs` writes, and the
//! image exposes the ports its command listens on.

use std::path::{Path, PathBuf};
use std::process::Command;
use stereonav_e2e::{TestResult, binary};

fn deploy(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(path)
}

/// A unit's `ExecStart=` command line, its `\` continuations joined, split on whitespace.
fn exec_start(unit: &str) -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
    let text = std::fs::read_to_string(deploy(unit))?;
    let start = text.find("ExecStart=").ok_or("no ExecStart=")?;
    let mut line = String::new();
    for l in text[start + "ExecStart=".len()..].lines() {
        let l = l.trim_end();
        match l.strip_suffix('\\') {
            Some(more) => line.push_str(more),
            None => {
                line.push_str(l);
                break;
            }
        }
        line.push(' ');
    }
    Ok(line.split_whitespace().map(str::to_owned).collect())
}

/// The Dockerfile's `ENTRYPOINT` and `CMD` (JSON arrays), joined.
fn docker_command() -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
    let text = std::fs::read_to_string(deploy("docker/Dockerfile"))?;
    let array = |key: &str| -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
        let line = text
            .lines()
            .find(|l| l.starts_with(key))
            .ok_or(format!("no {key}"))?;
        Ok(serde_json::from_str(line[key.len()..].trim())?)
    };
    let mut cmd = array("ENTRYPOINT ")?;
    cmd.extend(array("CMD ")?);
    Ok(cmd)
}

/// Fails unless every `--flag` of `args` is in `program [sub] --help`.
fn flags_are_known(program: &str, args: &[String]) -> TestResult {
    let name = Path::new(program)
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or("no program name")?;
    let mut help = Command::new(binary(name)?);
    let sub = args.first().filter(|a| !a.starts_with('-'));
    if let Some(sub) = sub {
        help.arg(sub);
    }
    let out = help.arg("--help").output()?;
    assert!(out.status.success(), "{name} {sub:?} --help failed");
    let help = String::from_utf8(out.stdout)?;
    for flag in args.iter().filter(|a| a.starts_with("--")) {
        let known = help
            .split(|c: char| c.is_whitespace() || c == ',' || c == '=')
            .any(|w| w == flag);
        assert!(known, "{name} {sub:?} does not take {flag}");
    }
    Ok(())
}

/// The value after `flag` in `args`.
fn value_of<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == flag)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

#[test]
fn the_units_and_the_image_pass_flags_the_binaries_take() -> TestResult {
    for unit in [
        "systemd/stereonav.service",
        "systemd/stereonav-agent.service",
    ] {
        let cmd = exec_start(unit)?;
        let (program, args) = cmd.split_first().ok_or("empty ExecStart")?;
        flags_are_known(program, args)?;
    }
    let cmd = docker_command()?;
    let (program, args) = cmd.split_first().ok_or("empty command")?;
    flags_are_known(program, args)?;
    // A unit that names a flag nobody has fails (the check can fail).
    let wrong = ["serve".to_owned(), "--no-such-flag".to_owned()];
    let caught = std::panic::catch_unwind(|| flags_are_known("stereonav", &wrong));
    assert!(caught.is_err(), "an unknown flag passed the check");
    Ok(())
}

#[test]
fn the_image_exposes_the_ports_its_command_listens_on() -> TestResult {
    let text = std::fs::read_to_string(deploy("docker/Dockerfile"))?;
    let exposed: Vec<u16> = text
        .lines()
        .filter_map(|l| l.strip_prefix("EXPOSE "))
        .flat_map(|l| l.split_whitespace().map(str::parse).collect::<Vec<_>>())
        .collect::<Result<_, _>>()?;
    let cmd = docker_command()?;
    let mut listened = Vec::new();
    for flag in ["--grpc-addr", "--http-addr", "--zenoh-endpoint"] {
        let addr = value_of(&cmd, flag).ok_or(format!("the command has no {flag}"))?;
        let port = addr.rsplit(':').next().ok_or("no port")?.parse::<u16>()?;
        listened.push(port);
    }
    assert_eq!(
        exposed, listened,
        "EXPOSE against --grpc-addr, --http-addr, --zenoh-endpoint"
    );
    Ok(())
}

#[test]
fn the_files_the_service_unit_names_are_the_ones_certs_writes() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-deploy-certs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(binary("stereonav")?)
        .args(["certs", "--robots", "scout-1", "--out-dir"])
        .arg(&dir)
        .output()?;
    assert!(
        out.status.success(),
        "certs: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cmd = exec_start("systemd/stereonav.service")?;
    for flag in ["--tls-cert", "--tls-key", "--client-ca", "--zenoh-acl"] {
        let path = value_of(&cmd, flag).ok_or(format!("the unit has no {flag}"))?;
        let file = Path::new(path).file_name().ok_or("no file name")?;
        assert!(
            dir.join(file).is_file(),
            "{flag} {path}: `stereonav certs` writes no {}",
            file.to_string_lossy()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
