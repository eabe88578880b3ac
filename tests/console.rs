//! Issue 18, 1: the web console in a real headless browser. Debian's Chromium (installed
//! by `.ci/run`; `STEREONAV_CHROMIUM` names another) opens `GET /` of a service a
//! simulated robot drives against, and is driven over the Chrome DevTools Protocol (a
//! WebSocket, tokio-tungstenite): the page loads without console errors, lists the
//! streaming robot, and its picture changes between two screenshots.

use base64::Engine as _;
use futures_util::{SinkExt as _, StreamExt as _};
use serde_json::{Value, json};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use stereonav_e2e::{TestError, TestResult, drive, drive_with, options, scene, serve};
use tokio_tungstenite::tungstenite::Message;

const ROBOT: &str = "console-1";
/// How long the page may take to show a robot or a new picture.
const PAGE_WAIT: Duration = Duration::from_secs(30);

/// Chromium, headless, with its DevTools endpoint on a free port and a fresh profile
/// (the flags the machine's notes give for a closed network), killed on drop.
struct Browser {
    child: Child,
    ws_url: String,
    _profile: TempDir,
}

struct TempDir(std::path::PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn start() -> Result<Self, TestError> {
        let exe =
            std::env::var("STEREONAV_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
        if !std::path::Path::new(&exe).exists() {
            return Err(format!(
                "no Chromium at {exe}: install Debian's chromium package (.ci/run does) or set STEREONAV_CHROMIUM"
            )
            .into());
        }
        let profile = TempDir(std::env::temp_dir().join(format!(
            "stereonav-console-{}-{}",
            std::process::id(),
            stereonav_e2e::free_port()?
        )));
        std::fs::create_dir_all(&profile.0)?;
        let mut child = Command::new(&exe)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                // Containers often have a small /dev/shm; Chromium then crashes without it.
                "--disable-dev-shm-usage",
                "--remote-debugging-port=0",
                "--window-size=1500,1100",
            ])
            .arg(format!("--user-data-dir={}", profile.0.display()))
            .arg("about:blank")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()?;
        const MARKER: &str = "DevTools listening on ";
        let rx = stereonav_e2e::lines_containing(child.stderr.take().ok_or("no stderr")?, MARKER);
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .map_err(|_| "Chromium printed no DevTools address in 30 s")?;
        let ws_url = line
            .split(MARKER)
            .nth(1)
            .ok_or("no address after the marker")?
            .trim()
            .to_owned();
        Ok(Self {
            child,
            ws_url,
            _profile: profile,
        })
    }
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A DevTools client attached to one page: commands answered by id, events kept.
struct Page {
    ws: Socket,
    next_id: u64,
    session: Option<String>,
    events: Vec<Value>,
}

impl Page {
    async fn open(browser: &Browser) -> Result<Self, TestError> {
        let (ws, _) = tokio_tungstenite::connect_async(browser.ws_url.as_str()).await?;
        let mut page = Self {
            ws,
            next_id: 0,
            session: None,
            events: Vec::new(),
        };
        let target = page
            .call("Target.createTarget", json!({ "url": "about:blank" }))
            .await?;
        let attached = page
            .call(
                "Target.attachToTarget",
                json!({ "targetId": target["targetId"], "flatten": true }),
            )
            .await?;
        page.session = Some(
            attached["sessionId"]
                .as_str()
                .ok_or("no session id")?
                .to_owned(),
        );
        for domain in ["Runtime.enable", "Log.enable", "Page.enable"] {
            page.call(domain, json!({})).await?;
        }
        Ok(page)
    }

    async fn call(&mut self, method: &str, params: Value) -> Result<Value, TestError> {
        self.next_id += 1;
        let id = self.next_id;
        let mut message = json!({ "id": id, "method": method, "params": params });
        if let Some(s) = &self.session {
            message["sessionId"] = json!(s);
        }
        self.ws.send(Message::text(message.to_string())).await?;
        loop {
            let next = tokio::time::timeout(Duration::from_secs(30), self.ws.next())
                .await
                .map_err(|_| format!("{method}: no answer in 30 s"))?
                .ok_or("DevTools connection closed")??;
            let Message::Text(text) = next else { continue };
            let v: Value = serde_json::from_str(&text)?;
            if v["id"] == json!(id) {
                if let Some(e) = v.get("error") {
                    return Err(format!("{method}: {e}").into());
                }
                return Ok(v["result"].clone());
            }
            if v.get("method").is_some() {
                self.events.push(v);
            }
        }
    }

    /// The value of a JavaScript expression in the page.
    async fn eval(&mut self, expression: &str) -> Result<Value, TestError> {
        let r = self
            .call(
                "Runtime.evaluate",
                json!({ "expression": expression, "returnByValue": true }),
            )
            .await?;
        if let Some(e) = r.get("exceptionDetails") {
            return Err(format!("{expression}: {e}").into());
        }
        Ok(r["result"]["value"].clone())
    }

    /// Evaluates `expression` until it is true.
    async fn wait_for(&mut self, expression: &str, what: &str) -> TestResult {
        let deadline = Instant::now() + PAGE_WAIT;
        while Instant::now() < deadline {
            if self.eval(expression).await? == json!(true) {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        Err(format!("{what}: not within {PAGE_WAIT:?}").into())
    }

    /// A PNG screenshot of the page, or of the rectangle `clip` (CSS pixels).
    async fn screenshot(&mut self, clip: Option<&Value>) -> Result<Vec<u8>, TestError> {
        let mut params = json!({ "format": "png" });
        if let Some(c) = clip {
            params["clip"] = json!({
                "x": c["x"], "y": c["y"], "width": c["width"], "height": c["height"], "scale": 1
            });
        }
        let shot = self.call("Page.captureScreenshot", params).await?;
        let data = shot["data"].as_str().ok_or("no screenshot data")?;
        Ok(base64::engine::general_purpose::STANDARD.decode(data)?)
    }

    /// Opens `url` in the page.
    async fn navigate(&mut self, url: &str) -> TestResult {
        self.call("Page.navigate", json!({ "url": url })).await?;
        Ok(())
    }

    /// The console errors, uncaught exceptions and failed loads the page reported.
    fn errors(&self) -> Vec<String> {
        self.events
            .iter()
            .filter_map(|e| {
                let p = &e["params"];
                match e["method"].as_str()? {
                    "Runtime.consoleAPICalled"
                        if matches!(p["type"].as_str(), Some("error" | "assert")) =>
                    {
                        Some(format!("console.{}: {}", p["type"], p["args"]))
                    }
                    "Runtime.exceptionThrown" => {
                        Some(format!("exception: {}", p["exceptionDetails"]))
                    }
                    "Log.entryAdded" if p["entry"]["level"] == "error" => {
                        Some(format!("log: {} {}", p["entry"]["text"], p["entry"]["url"]))
                    }
                    _ => None,
                }
            })
            .collect()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_shows_a_streaming_robot_live() -> TestResult {
    let svc = serve(&[])?;
    let room = scene("corridor-box.toml")?;
    let mut opts = options(ROBOT, [3.0, 0.0]);
    opts.max_duration = Duration::from_secs(60);
    let grpc = svc.grpc;
    let robot = tokio::spawn(async move { drive(&room, &opts, grpc).await.map(|t| t.outcome) });
    let browser = Browser::start()?;
    let mut page = Page::open(&browser).await?;
    page.call(
        "Page.navigate",
        json!({ "url": format!("http://127.0.0.1:{}/", svc.http) }),
    )
    .await?;
    page.wait_for(
        &format!("document.querySelector('#robots tbody')?.innerText.includes('{ROBOT}') === true"),
        "the robot listed",
    )
    .await?;
    let img = format!("document.querySelector('article[data-robot=\"{ROBOT}\"] img')");
    let shown = format!(
        "({img}?.complete && {img}.naturalWidth > 0 && {img}.dataset.sequence !== undefined) === true"
    );
    page.wait_for(&shown, "a picture shown").await?;
    let rect = page
        .eval(&format!(
            "(() => {{ const r = {img}.getBoundingClientRect(); return {{ x: r.x, y: r.y, width: r.width, height: r.height }}; }})()"
        ))
        .await?;
    let first_sequence = page.eval(&format!("{img}.dataset.sequence")).await?;
    let first = page.screenshot(Some(&rect)).await?;
    page.wait_for(
        &format!("({shown}) && {img}.dataset.sequence !== {first_sequence}"),
        "a newer picture",
    )
    .await?;
    let second_sequence = page.eval(&format!("{img}.dataset.sequence")).await?;
    let second = page.screenshot(Some(&rect)).await?;
    println!(
        "console: pictures of frames {first_sequence} and {second_sequence}, {} and {} bytes, {}×{} px on the page",
        first.len(),
        second.len(),
        rect["width"],
        rect["height"]
    );
    assert!(first.starts_with(b"\x89PNG") && second.starts_with(b"\x89PNG"));
    assert_ne!(
        first, second,
        "the picture did not change between two screenshots"
    );
    // The page as a user sees it (the README's screenshot is one of these).
    let whole = page.screenshot(None).await?;
    let shot = std::env::temp_dir().join(format!("stereonav-console-{}.png", std::process::id()));
    std::fs::write(&shot, &whole)?;
    println!("console: the whole page in {}", shot.display());
    // The calibration plot is drawn once the history is read.
    page.wait_for(
        &format!(
            "document.querySelector('article[data-robot=\"{ROBOT}\"] canvas').getContext('2d').getImageData(80, 60, 500, 140).data.some((v, i) => i % 4 !== 3 && v > 0)"
        ),
        "the calibration plot drawn",
    )
    .await?;
    // A last round trip collects what the page reported meanwhile.
    page.eval("1").await?;
    let errors = page.errors();
    assert!(errors.is_empty(), "the page reported errors: {errors:#?}");
    robot.abort();
    Ok(())
}

const OPERATOR_TOKEN: &str = "ops-secret";
const ROBOT_TOKEN: &str = "robot-secret";

/// With `--tokens`, the page asks for a token and the robot appears once an operator's is
/// typed in; a token given in the address (`#token=`) is used and taken out of the address.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_asks_for_an_operator_token() -> TestResult {
    const ROBOT: &str = "console-2";
    let dir = std::env::temp_dir().join(format!("stereonav-console-auth-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let tokens = dir.join("tokens.toml");
    let digest = stereonav_server::auth::token_digest;
    std::fs::write(
        &tokens,
        format!(
            "[[token]]\nname = \"ops\"\nsha256 = \"{}\"\nrole = \"operator\"\n\n\
             [[token]]\nname = \"{ROBOT}\"\nsha256 = \"{}\"\nrole = \"robot\"\nrobot_id = \"{ROBOT}\"\n",
            digest(OPERATOR_TOKEN),
            digest(ROBOT_TOKEN)
        ),
    )?;
    let svc = serve(&["--no-zenoh", "--tokens", tokens.to_str().ok_or("path")?])?;
    let room = scene("corridor-box.toml")?;
    let mut opts = options(ROBOT, [3.0, 0.0]);
    opts.max_duration = Duration::from_secs(60);
    let transport = stereonav_agent::transport::GrpcTransport {
        url: format!("http://127.0.0.1:{}", svc.grpc),
        token: Some(ROBOT_TOKEN.into()),
        ca_pem: None,
        identity_pem: None,
    };
    let robot = tokio::spawn(async move {
        drive_with(&room, &opts, &transport)
            .await
            .map(|t| t.outcome)
    });
    let browser = Browser::start()?;
    let listed =
        format!("document.querySelector('#robots tbody')?.innerText.includes('{ROBOT}') === true");
    let shown = format!(
        "(() => {{ const i = document.querySelector('article[data-robot=\"{ROBOT}\"] img'); return Boolean(i && i.complete && i.naturalWidth > 0); }})()"
    );
    // Without a token: the form, and no robot.
    let mut page = Page::open(&browser).await?;
    page.navigate(&format!("http://127.0.0.1:{}/", svc.http))
        .await?;
    page.wait_for(
        "document.getElementById('login')?.hidden === false",
        "the token form",
    )
    .await?;
    let status = page
        .eval("document.getElementById('status').textContent")
        .await?;
    assert_eq!(status, json!("the service asks for a token"));
    assert_eq!(page.eval(&listed).await?, json!(false));
    // A robot's token may not watch.
    page.eval(&format!(
        "document.getElementById('token').value = '{ROBOT_TOKEN}'; document.getElementById('login').requestSubmit(); true"
    ))
    .await?;
    page.wait_for(
        "document.getElementById('status').textContent.includes('operator role needed')",
        "a robot token refused",
    )
    .await?;
    // An operator's token typed in: the robot and its picture.
    page.eval(&format!(
        "document.getElementById('token').value = '{OPERATOR_TOKEN}'; document.getElementById('login').requestSubmit(); true"
    ))
    .await?;
    page.wait_for(&listed, "the robot listed after the token")
        .await?;
    page.wait_for(&shown, "its picture after the token").await?;
    // The refusals are the only errors the page reported.
    page.eval("1").await?;
    let reported = page.errors();
    let errors: Vec<&String> = reported
        .iter()
        .filter(|e| !(e.contains("status of 401") || e.contains("status of 403")))
        .collect();
    println!(
        "console: {} refusals reported by the page",
        reported.len() - errors.len()
    );
    assert!(errors.is_empty(), "the page reported errors: {errors:#?}");
    // In the address, in a fresh tab (its own session storage): used, then taken out.
    let mut page = Page::open(&browser).await?;
    page.navigate(&format!(
        "http://127.0.0.1:{}/#token={OPERATOR_TOKEN}",
        svc.http
    ))
    .await?;
    page.wait_for(&listed, "the robot listed with the token in the address")
        .await?;
    assert_eq!(page.eval("location.hash").await?, json!(""));
    assert!(page.errors().is_empty(), "{:#?}", page.errors());
    robot.abort();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
