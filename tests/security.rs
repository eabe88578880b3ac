//! `stereonav serve --tokens` as a real process on loopback: each role allowed and refused
//! over gRPC and REST, the probes left open, the agent's token, and the secure default
//! (no authentication: loopback only unless `--allow-unauthenticated`).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use stereonav_agent::transport::{GrpcTransport, Transport};
use stereonav_e2e::{Service, TestError, TestResult, binary, grpc_client as client, http, serve};
use stereonav_proto::{FrameRequest, pb};
use stereonav_server::auth::token_digest;

const ROBOT: &str = "robot-secret";
const OPERATOR: &str = "ops-secret";
const ADMIN: &str = "admin-secret";

/// TOKENS.toml with one robot (`scout-1`), one operator and one admin.
fn tokens_file() -> Result<std::path::PathBuf, TestError> {
    // One file per call: the tests run at once, and a file rewritten while another test's
    // service reads it could be read half-written.
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("stereonav-security-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join(format!("tokens-{n}.toml"));
    std::fs::write(
        &path,
        format!(
            "[[token]]\nname = \"scout-1\"\nsha256 = \"{}\"\nrole = \"robot\"\nrobot_id = \"scout-1\"\n\n\
             [[token]]\nname = \"ops\"\nsha256 = \"{}\"\nrole = \"operator\"\n\n\
             [[token]]\nname = \"root\"\nsha256 = \"{}\"\nrole = \"admin\"\n",
            token_digest(ROBOT),
            token_digest(OPERATOR),
            token_digest(ADMIN)
        ),
    )?;
    Ok(path)
}

fn start() -> Result<Service, TestError> {
    let tokens = tokens_file()?;
    let tokens = tokens.to_str().ok_or("temp path is not UTF-8")?;
    let svc = serve(&["--no-zenoh", "--tokens", tokens])?;
    let deadline = Instant::now() + Duration::from_secs(30);
    // The readiness probe needs no token.
    while http(svc.http, "GET", "/readyz", None)?.0 != 200 {
        if Instant::now() > deadline {
            return Err("not ready in 30 s".into());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(svc)
}

fn frame(robot: &str, seq: u64) -> Result<pb::StereoFrame, TestError> {
    let scene = stereonav_sim::scenes::room();
    let camera = scene.camera_model()?;
    let r = stereonav_sim::render(&scene)?;
    Ok(pb::StereoFrame {
        robot_id: robot.into(),
        sequence: seq,
        capture_time_ns: 1,
        camera: Some(pb::Camera::from(&camera)),
        left: Some(stereonav_proto::raw_mono8(&r.left)),
        right: Some(stereonav_proto::raw_mono8(&r.right)),
        goal: None,
        odom_pose: None,
        forget_blind_zone: false,
    })
}

/// The room's rendered pair as robot `robot`'s frame `seq`, as the agent sends it.
fn room_request(robot: &str, seq: u64) -> Result<FrameRequest, TestError> {
    let scene = stereonav_sim::scenes::room();
    let r = stereonav_sim::render(&scene)?;
    Ok(FrameRequest {
        robot_id: robot.into(),
        sequence: seq,
        capture_time_ns: 1,
        camera: Some(scene.camera_model()?),
        images: stereonav_proto::EncodedPair::mono8(&r.left, &r.right),
        goal: None,
        odom: None,
        forget_blind_zone: false,
    })
}

/// `stereonav certs` into `dir` for robots scout-1 and scout-2.
fn make_certs(dir: &std::path::Path) -> Result<(), TestError> {
    let out = Command::new(binary("stereonav")?)
        .args(["certs", "--out-dir"])
        .arg(dir)
        .args(["--robots", "scout-1,scout-2"])
        .output()?;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(())
}

/// The first answer on `link`, within 30 s.
async fn first_answer(
    link: &mut stereonav_agent::transport::Link,
) -> Result<Option<Result<stereonav_proto::FrameAnswer, String>>, TestError> {
    Ok(tokio::time::timeout(Duration::from_secs(30), link.results.recv()).await?)
}

fn with_token<T>(message: T, token: Option<&str>) -> Result<tonic::Request<T>, TestError> {
    let mut request = tonic::Request::new(message);
    if let Some(t) = token {
        request
            .metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse()?);
    }
    Ok(request)
}

#[tokio::test]
async fn grpc_roles_are_allowed_and_refused() -> TestResult {
    let svc = start()?;
    let mut c = client(svc.grpc).await?;
    let code =
        |r: Result<tonic::Response<pb::FrameResult>, tonic::Status>| r.err().map(|s| s.code());
    // No token, a wrong one: UNAUTHENTICATED.
    let none = c.process(with_token(frame("scout-1", 1)?, None)?).await;
    assert_eq!(code(none), Some(tonic::Code::Unauthenticated));
    let wrong = c
        .process(with_token(frame("scout-1", 1)?, Some("guess"))?)
        .await;
    assert_eq!(code(wrong), Some(tonic::Code::Unauthenticated));
    // The robot as itself: served. As another robot, or an operator sending frames:
    // PERMISSION_DENIED.
    let own = c
        .process(with_token(frame("scout-1", 1)?, Some(ROBOT))?)
        .await?;
    assert_eq!(own.into_inner().robot_id, "scout-1");
    let other = c
        .process(with_token(frame("scout-2", 1)?, Some(ROBOT))?)
        .await;
    assert_eq!(code(other), Some(tonic::Code::PermissionDenied));
    let ops = c
        .process(with_token(frame("scout-1", 2)?, Some(OPERATOR))?)
        .await;
    assert_eq!(code(ops), Some(tonic::Code::PermissionDenied));
    // A stream: refused at its start without a token; ended with PERMISSION_DENIED at a
    // frame of another robot.
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    let refused = c
        .stream(with_token(
            tokio_stream::wrappers::ReceiverStream::new(rx),
            None,
        )?)
        .await;
    assert_eq!(
        refused.err().map(|s| s.code()),
        Some(tonic::Code::Unauthenticated)
    );
    drop(tx);
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    let mut results = c
        .stream(with_token(
            tokio_stream::wrappers::ReceiverStream::new(rx),
            Some(ROBOT),
        )?)
        .await?
        .into_inner();
    tx.send(frame("scout-1", 3)?).await?;
    assert_eq!(results.message().await?.ok_or("ended")?.sequence, 3);
    tx.send(frame("scout-2", 1)?).await?;
    let end = results
        .message()
        .await
        .expect_err("another robot's frame ends the stream");
    assert_eq!(end.code(), tonic::Code::PermissionDenied, "{end:?}");
    // Calibration: the robot reads its own, not another's; only the admin resets.
    let read = |id: &str, t: &str| {
        with_token(
            pb::CalibrationRequest {
                robot_id: id.into(),
            },
            Some(t),
        )
    };
    assert!(c.get_calibration(read("scout-1", ROBOT)?).await.is_ok());
    let theirs = c.get_calibration(read("scout-2", ROBOT)?).await;
    assert_eq!(
        theirs.err().map(|s| s.code()),
        Some(tonic::Code::PermissionDenied)
    );
    let reset = c.reset_calibration(read("scout-1", OPERATOR)?).await;
    assert_eq!(
        reset.err().map(|s| s.code()),
        Some(tonic::Code::PermissionDenied)
    );
    let reset = c.reset_calibration(read("scout-1", ADMIN)?).await?;
    assert_eq!(reset.into_inner().robot_id, "scout-1");
    Ok(())
}

#[tokio::test]
async fn rest_roles_are_allowed_and_refused() -> TestResult {
    let svc = start()?;
    // A session to read.
    let mut c = client(svc.grpc).await?;
    c.process(with_token(frame("scout-1", 1)?, Some(ROBOT))?)
        .await?;
    let port = svc.http;
    assert_eq!(http(port, "GET", "/healthz", None)?.0, 200);
    let (status, body) = http(port, "GET", "/v1/robots", None)?;
    assert_eq!(status, 401, "{body}");
    assert!(body.contains("Bearer"), "{body}");
    assert_eq!(http(port, "GET", "/v1/robots", Some("guess"))?.0, 401);
    assert_eq!(http(port, "GET", "/v1/robots", Some(ROBOT))?.0, 403);
    let (status, body) = http(port, "GET", "/v1/robots", Some(OPERATOR))?;
    assert_eq!(status, 200);
    assert!(body.contains("scout-1"), "{body}");
    assert_eq!(http(port, "GET", "/metrics", Some(OPERATOR))?.0, 200);
    assert_eq!(http(port, "GET", "/metrics", None)?.0, 401);
    assert_eq!(
        http(port, "GET", "/v1/robots/scout-1/calibration", Some(ROBOT))?.0,
        200
    );
    assert_eq!(
        http(port, "GET", "/v1/robots/scout-2/calibration", Some(ROBOT))?.0,
        403
    );
    let reset = "/v1/robots/scout-1/calibration/reset";
    assert_eq!(http(port, "POST", reset, Some(OPERATOR))?.0, 403);
    assert_eq!(http(port, "POST", reset, Some(ROBOT))?.0, 403);
    assert_eq!(http(port, "POST", reset, Some(ADMIN))?.0, 200);
    Ok(())
}

#[tokio::test]
async fn the_agent_streams_with_its_token() -> TestResult {
    let svc = start()?;
    let with = GrpcTransport {
        url: format!("http://127.0.0.1:{}", svc.grpc),
        token: Some(ROBOT.into()),
        ca_pem: None,
        identity_pem: None,
    };
    let mut link = with.open().await?;
    link.frames.send(room_request("scout-1", 1)?).await?;
    let answer = first_answer(&mut link).await?.ok_or("no result")?;
    assert_eq!(answer?.sequence, 1);
    // Without the token the service refuses the stream.
    let without = GrpcTransport {
        url: format!("http://127.0.0.1:{}", svc.grpc),
        token: None,
        ca_pem: None,
        identity_pem: None,
    };
    match without.open().await {
        Err(e) => assert!(format!("{e:#}").contains("no credentials"), "{e:#}"),
        Ok(_) => return Err("a stream without a token was opened".into()),
    }
    Ok(())
}

#[test]
fn without_tokens_it_will_not_listen_beyond_loopback() -> TestResult {
    let out = Command::new(binary("stereonav")?)
        .args(["serve", "--no-zenoh", "--grpc-addr", "0.0.0.0:0"])
        .args(["--http-addr", "127.0.0.1:0"])
        .stdout(Stdio::null())
        .output()?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("gRPC would listen on 0.0.0.0:0 without authentication"),
        "{stderr}"
    );
    // Told to, it does, and says where.
    let mut child = Command::new(binary("stereonav")?)
        .args(["serve", "--no-zenoh", "--grpc-addr", "0.0.0.0:0"])
        .args(["--http-addr", "127.0.0.1:0", "--allow-unauthenticated"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()?;
    let rx = stereonav_e2e::lines_containing(
        child.stderr.take().ok_or("no stderr")?,
        "stereonav serve: gRPC on",
    );
    let banner = rx.recv_timeout(Duration::from_secs(30));
    child.kill()?;
    child.wait()?;
    let banner = banner.map_err(|_| "no banner in 30 s")?;
    assert!(banner.contains("gRPC on 0.0.0.0:"), "{banner}");
    Ok(())
}

#[tokio::test]
async fn tls_with_generated_certificates_and_a_foreign_ca_refused() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-certs-{}", std::process::id()));
    make_certs(&dir)?;
    let foreign = dir.join("foreign");
    make_certs(&foreign)?;
    for f in [
        "ca.pem",
        "ca.key",
        "server.pem",
        "server.key",
        "scout-1.pem",
        "scout-1.key",
    ] {
        assert!(dir.join(f).is_file(), "{f} was not written");
    }
    let path = |f: &str| dir.join(f).to_string_lossy().into_owned();
    let tokens = tokens_file()?;
    let tokens = tokens.to_string_lossy().into_owned();
    let svc = serve(&[
        "--no-zenoh",
        "--tokens",
        &tokens,
        "--tls-cert",
        &path("server.pem"),
        "--tls-key",
        &path("server.key"),
    ])?;
    let transport = |ca: &std::path::Path| -> Result<GrpcTransport, TestError> {
        Ok(GrpcTransport {
            url: format!("https://127.0.0.1:{}", svc.grpc),
            token: Some(ROBOT.into()),
            ca_pem: Some(std::fs::read(ca)?),
            identity_pem: None,
        })
    };
    // The handshake with the generated CA, and a frame answered over it.
    let mut link = transport(&dir.join("ca.pem"))?.open().await?;
    link.frames.send(room_request("scout-1", 1)?).await?;
    let answer = first_answer(&mut link).await?.ok_or("no result over TLS")?;
    assert_eq!(answer?.sequence, 1);
    // A client that trusts another CA refuses the service's certificate.
    match transport(&foreign.join("ca.pem"))?.open().await {
        Err(e) => assert!(
            format!("{e:?}").to_lowercase().contains("certificate"),
            "{e:?}"
        ),
        Ok(_) => return Err("a foreign CA accepted the service".into()),
    }
    // REST over HTTPS: plain HTTP on its port gets no answer, an HTTPS client with the CA
    // gets its 401.
    assert!(http(svc.http, "GET", "/healthz", None).is_err());
    let ca = std::fs::read(dir.join("ca.pem"))?;
    let status = https_status(svc.http, "/v1/robots", &ca).await?;
    assert_eq!(status, 401);
    Ok(())
}

/// The status of an HTTPS GET that trusts `ca_pem`.
async fn https_status(port: u16, path: &str, ca_pem: &[u8]) -> Result<u16, TestError> {
    Ok(https_get(port, path, ca_pem, None).await?.0)
}

/// An HTTPS GET that trusts `ca_pem` (rustls over TCP, HTTP/1.1 by hand), with a bearer
/// token if given: status and body.
async fn https_get(
    port: u16,
    path: &str,
    ca_pem: &[u8],
    token: Option<&str>,
) -> Result<(u16, String), TestError> {
    use rustls::pki_types::pem::PemObject as _;
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    let mut roots = rustls::RootCertStore::empty();
    for cert in rustls::pki_types::CertificateDer::pem_slice_iter(ca_pem) {
        roots.add(cert?)?;
    }
    let config = rustls::ClientConfig::builder_with_provider(std::sync::Arc::new(
        stereonav_server::tls::ring_provider(),
    ))
    .with_safe_default_protocol_versions()?
    .with_root_certificates(roots)
    .with_no_client_auth();
    let connector = tokio_rustls::TlsConnector::from(std::sync::Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(("127.0.0.1", port)).await?;
    let name = rustls::pki_types::ServerName::try_from("127.0.0.1")?;
    let mut tls = connector.connect(name, tcp).await?;
    tls.write_all(
        format!(
            "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n{}\r\n",
            token.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"))
        )
        .as_bytes(),
    )
    .await?;
    let mut text = Vec::new();
    let _ = tls.read_to_end(&mut text).await;
    let text = String::from_utf8_lossy(&text);
    let status = text.split_whitespace().nth(1).ok_or("no status")?.parse()?;
    let body = text
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_owned();
    Ok((status, body))
}

#[tokio::test]
async fn a_robot_certificate_authenticates_as_its_robot() -> TestResult {
    let dir = std::env::temp_dir().join(format!("stereonav-mtls-{}", std::process::id()));
    make_certs(&dir)?;
    let path = |f: &str| dir.join(f).to_string_lossy().into_owned();
    // No tokens: the client CA alone is the authentication.
    let svc = serve(&[
        "--no-zenoh",
        "--tls-cert",
        &path("server.pem"),
        "--tls-key",
        &path("server.key"),
        "--client-ca",
        &path("ca.pem"),
    ])?;
    let transport = |with_certificate: bool| -> Result<GrpcTransport, TestError> {
        Ok(GrpcTransport {
            url: format!("https://127.0.0.1:{}", svc.grpc),
            token: None,
            ca_pem: Some(std::fs::read(dir.join("ca.pem"))?),
            identity_pem: if with_certificate {
                Some((
                    std::fs::read(dir.join("scout-1.pem"))?,
                    std::fs::read(dir.join("scout-1.key"))?,
                ))
            } else {
                None
            },
        })
    };
    let mut link = transport(true)?.open().await?;
    link.frames.send(room_request("scout-1", 1)?).await?;
    let answer = first_answer(&mut link)
        .await?
        .ok_or("no result for the certificate's robot")?;
    assert_eq!(answer?.robot_id, "scout-1");
    // Another robot's id under scout-1's certificate: the stream ends.
    let mut link = transport(true)?.open().await?;
    link.frames.send(room_request("scout-2", 1)?).await?;
    let end = first_answer(&mut link).await?;
    assert!(end.is_none(), "a frame of scout-2 was answered: {end:?}");
    // Neither a certificate nor a token: refused.
    match transport(false)?.open().await {
        Err(e) => assert!(format!("{e:#}").contains("no credentials"), "{e:#}"),
        Ok(_) => return Err("a stream without credentials was opened".into()),
    }
    Ok(())
}

/// A Zenoh client of `endpoint` over TLS, with robot `robot`'s certificate (or none).
async fn zenoh_robot(
    endpoint: &str,
    dir: &std::path::Path,
    robot: Option<&str>,
) -> Result<zenoh::Session, stereonav_common::zenoh_link::ZenohLinkError> {
    stereonav_common::zenoh_link::ZenohEndpoints {
        tls: Some(stereonav_common::zenoh_link::ZenohTls {
            root_ca: Some(dir.join("ca.pem")),
            certificate: robot.map(|r| dir.join(format!("{r}.pem"))),
            private_key: robot.map(|r| dir.join(format!("{r}.key"))),
            mtls: robot.is_some(),
        }),
        ..stereonav_common::zenoh_link::ZenohEndpoints::client_of(endpoint)
    }
    .open()
    .await
}

/// Zenoh over TLS with the access control `stereonav certs` writes: scout-1's certificate
/// streams under its own keys and gets results; its frames put under scout-2's key are
/// refused by the ACL (no session for scout-2 ever appears); no certificate, no link.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_acl_confines_a_robot_certificate_to_its_own_keys() -> TestResult {
    use prost::Message as _;
    let dir = std::env::temp_dir().join(format!("stereonav-zacl-{}", std::process::id()));
    make_certs(&dir)?;
    let path = |f: &str| dir.join(f).to_string_lossy().into_owned();
    let endpoint = format!("tls/localhost:{}", stereonav_e2e::free_port()?);
    let tokens = tokens_file()?;
    let svc = serve(&[
        "--tokens",
        tokens.to_str().ok_or("temp path is not UTF-8")?,
        "--zenoh-endpoint",
        &endpoint,
        "--tls-cert",
        &path("server.pem"),
        "--tls-key",
        &path("server.key"),
        "--client-ca",
        &path("ca.pem"),
        "--zenoh-acl",
        &path("zenoh-acl.json5"),
    ])?;
    let z = zenoh_robot(&endpoint, &dir, Some("scout-1")).await?;
    let results = z
        .declare_subscriber("stereonav/scout-1/results")
        .await
        .map_err(|e| format!("subscriber: {e}"))?;
    let put = |key: &'static str, robot: &'static str, seq: u64| {
        let z = z.clone();
        async move {
            let bytes = frame(robot, seq)?.encode_to_vec();
            z.put(key, bytes)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .map_err(|e| TestError::from(format!("put on {key}: {e}")))
        }
    };
    // Another robot's key first, then its own, until a result comes (declarations
    // propagate asynchronously).
    let mut answered = None;
    for seq in 1..=10u64 {
        put("stereonav/scout-2/frames", "scout-2", seq).await?;
        put("stereonav/scout-1/frames", "scout-1", seq).await?;
        if let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_secs(3), results.recv_async()).await
        {
            answered = Some(pb::FrameResult::decode(
                sample.payload().to_bytes().as_ref(),
            )?);
            break;
        }
    }
    let answered = answered.ok_or("no result for scout-1 over Zenoh TLS")?;
    assert_eq!(answered.robot_id, "scout-1");
    let ca = std::fs::read(dir.join("ca.pem"))?;
    let (status, robots) = https_get(svc.http, "/v1/robots", &ca, Some(OPERATOR)).await?;
    assert_eq!(status, 200);
    assert!(robots.contains("\"scout-1\""), "{robots}");
    assert!(
        !robots.contains("scout-2"),
        "a frame under scout-2's key got through: {robots}"
    );
    // Without a client certificate the mTLS handshake fails: no session opens.
    assert!(
        zenoh_robot(&endpoint, &dir, None).await.is_err(),
        "a Zenoh client without a certificate connected"
    );
    Ok(())
}
