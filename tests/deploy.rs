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

/// The Dockerfile's stage `name`: from its `FROM … AS name` to the next `FROM`.
fn docker_stage(name: &str) -> Result<String, Box<dyn std::error::Error + Send + Sync>> {
    let text = std::fs::read_to_string(deploy("docker/Dockerfile"))?;
    let marker = format!(" AS {name}");
    let start = text
        .lines()
        .position(|l| l.starts_with("FROM ") && l.ends_with(&marker))
        .ok_or(format!("no stage {name}"))?;
    Ok(text
        .lines()
        .skip(start)
        .enumerate()
        .take_while(|(i, l)| *i == 0 || !l.starts_with("FROM "))
        .map(|(_, l)| format!("{l}\n"))
        .collect())
}

/// The Dockerfile's service stage's `ENTRYPOINT` and `CMD` (JSON arrays), joined.
fn docker_command() -> Result<Vec<String>, Box<dyn std::error::Error + Send + Sync>> {
    let text = docker_stage("runtime")?;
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
    let text = docker_stage("runtime")?;
    let exposed: Vec<u16> = text
        .lines()
        .filter_map(|l| l.strip_prefix("EXPOSE "))
        .flat_map(|l| l.split_whitespace().map(str::parse).collect::<Vec<_>>())
        .collect::<Result<_, _>>()?;
    let cmd = docker_command()?;
    let mut listened = Vec::new();
    for flag in [
        "--grpc-addr",
        "--http-addr",
        "--zenoh-endpoint",
        "--grpc-health-addr",
    ] {
        let addr = value_of(&cmd, flag).ok_or(format!("the command has no {flag}"))?;
        let port = addr.rsplit(':').next().ok_or("no port")?.parse::<u16>()?;
        listened.push(port);
    }
    assert_eq!(
        exposed, listened,
        "EXPOSE against --grpc-addr, --http-addr, --zenoh-endpoint, --grpc-health-addr"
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

type Error = Box<dyn std::error::Error + Send + Sync>;

/// The YAML documents of a file.
fn yaml_documents(path: &str) -> Result<Vec<serde_yaml::Value>, Error> {
    use serde::Deserialize as _;
    let text = std::fs::read_to_string(deploy(path))?;
    serde_yaml::Deserializer::from_str(&text)
        .map(|d| serde_yaml::Value::deserialize(d).map_err(Error::from))
        .collect()
}

/// The document of `kind` named `name`.
fn resource<'a>(
    docs: &'a [serde_yaml::Value],
    kind: &str,
    name: &str,
) -> Result<&'a serde_yaml::Value, Error> {
    docs.iter()
        .find(|d| d["kind"].as_str() == Some(kind) && d["metadata"]["name"].as_str() == Some(name))
        .ok_or_else(|| format!("no {kind} {name}").into())
}

fn strings(v: &serde_yaml::Value) -> Vec<String> {
    v.as_sequence()
        .map(|s| {
            s.iter()
                .filter_map(|x| x.as_str().map(str::to_owned))
                .collect()
        })
        .unwrap_or_default()
}

/// The port of an address flag's value, `HOST:PORT`.
fn port_of(args: &[String], flag: &str) -> Result<u64, Error> {
    let addr = value_of(args, flag).ok_or(format!("no {flag}"))?;
    Ok(addr.rsplit(':').next().ok_or("no port")?.parse()?)
}

/// A serve configuration's text as the service reads it.
fn serve_config(text: &str) -> Result<stereonav_server::serve::ServeConfig, Error> {
    let path = std::env::temp_dir().join(format!(
        "stereonav-deploy-serve-{}-{}.toml",
        std::process::id(),
        text.len()
    ));
    std::fs::write(&path, text)?;
    let config = stereonav_server::serve::ServeConfig::load(
        Some(&path),
        &stereonav_server::serve::Overrides::default(),
    );
    let _ = std::fs::remove_file(&path);
    Ok(config?)
}

/// The router configuration's link lease, ms.
fn router_lease_ms(json5: &str) -> Result<u64, Error> {
    let config = zenoh::Config::from_json5(json5).map_err(|e| e.to_string())?;
    let lease = config
        .get_json("transport/link/tx/lease")
        .map_err(|e| e.to_string())?;
    Ok(lease.trim().parse()?)
}

#[test]
fn the_kubernetes_service_probes_and_ports_match_its_command() -> TestResult {
    let docs = yaml_documents("k8s/service.yaml")?;
    let deployment = resource(&docs, "Deployment", "stereonav")?;
    let container = &deployment["spec"]["template"]["spec"]["containers"][0];
    let args = strings(&container["args"]);
    flags_are_known("stereonav", &args)?;
    assert_eq!(value_of(&args, "--replica-id"), Some("$(POD_NAME)"));
    let env = strings(
        &container["env"]
            .as_sequence()
            .map(|e| e.iter().map(|v| v["name"].clone()).collect())
            .unwrap_or(serde_yaml::Value::Null),
    );
    assert!(
        env.contains(&"POD_NAME".to_owned()),
        "POD_NAME not set: {env:?}"
    );
    let (grpc, http, health) = (
        port_of(&args, "--grpc-addr")?,
        port_of(&args, "--http-addr")?,
        port_of(&args, "--grpc-health-addr")?,
    );
    let container_ports: Vec<u64> = container["ports"]
        .as_sequence()
        .ok_or("no ports")?
        .iter()
        .filter_map(|p| p["containerPort"].as_u64())
        .collect();
    assert_eq!(container_ports, vec![grpc, http, health]);
    let readiness = &container["readinessProbe"]["httpGet"];
    assert_eq!(readiness["path"].as_str(), Some("/readyz"));
    assert_eq!(readiness["port"].as_u64(), Some(http));
    // TLS on REST (--tls-cert): the probe speaks HTTPS.
    assert!(value_of(&args, "--tls-cert").is_some());
    assert_eq!(readiness["scheme"].as_str(), Some("HTTPS"));
    assert_eq!(
        container["livenessProbe"]["grpc"]["port"].as_u64(),
        Some(health),
        "the native gRPC probe goes to the plaintext health port"
    );
    let service = resource(&docs, "Service", "stereonav")?;
    for p in service["spec"]["ports"].as_sequence().ok_or("no ports")? {
        let target = p["targetPort"].as_u64().ok_or("no targetPort")?;
        assert!(container_ports.contains(&target), "Service port {target}");
    }
    // The config the pods mount is one the service reads, with the router's lease.
    let config_map = resource(&docs, "ConfigMap", "stereonav")?;
    let config = serve_config(
        config_map["data"]["serve.toml"]
            .as_str()
            .ok_or("no serve.toml")?,
    )?;
    let router = yaml_documents("k8s/router.yaml")?;
    let router_config = resource(&router, "ConfigMap", "zenoh-router")?["data"]["router.json5"]
        .as_str()
        .ok_or("no router.json5")?
        .to_owned();
    assert_eq!(
        config.zenoh.lease_ms,
        Some(router_lease_ms(&router_config)?)
    );
    assert!(
        router_config.contains("\"stereonav/*/state\""),
        "no state storage"
    );
    // The Zenoh endpoint the replicas connect to is the router's Service.
    let router_service = resource(&router, "Service", "zenoh-router")?;
    let router_port = router_service["spec"]["ports"][0]["port"]
        .as_u64()
        .ok_or("no port")?;
    assert_eq!(
        value_of(&args, "--zenoh-connect"),
        Some(format!("tcp/zenoh-router:{router_port}").as_str())
    );
    Ok(())
}

#[test]
fn the_compose_fleet_passes_flags_the_binaries_take() -> TestResult {
    let docs = yaml_documents("compose.yaml")?;
    let services = docs.first().ok_or("empty compose.yaml")?["services"]
        .as_mapping()
        .ok_or("no services")?;
    let mut replicas = 0;
    for (name, service) in services {
        let name = name.as_str().unwrap_or_default();
        let command = strings(&service["command"]);
        let target = service["build"]["target"].as_str();
        let image = service["image"].as_str().unwrap_or_default();
        match name {
            "router" => assert!(image.starts_with("eclipse/zenoh:"), "{image}"),
            _ if name.starts_with("replica-") => {
                flags_are_known("stereonav", &command)?;
                assert_eq!(value_of(&command, "--replica-id"), Some(name));
                assert_eq!(
                    value_of(&command, "--zenoh-connect"),
                    Some("tcp/router:7447")
                );
                replicas += 1;
            }
            _ if name.starts_with("robot-") => {
                assert!(target == Some("agent") || image == "stereonav-agent:dev");
                flags_are_known("stereonav-agent", &command)?;
            }
            _ => return Err(format!("unexpected compose service {name}").into()),
        }
    }
    assert_eq!(replicas, 3);
    let config = serve_config(&std::fs::read_to_string(deploy("compose-serve.toml"))?)?;
    let router = std::fs::read_to_string(deploy("zenoh/router.json5"))?;
    assert_eq!(config.zenoh.lease_ms, Some(router_lease_ms(&router)?));
    Ok(())
}
