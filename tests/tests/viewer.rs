//! Browser test of the web viewer: a real server with three simulated robots over zenoh, and
//! headless Chromium loading `http://127.0.0.1:PORT/`.
//!
//! Chromium is driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`: NUL-
//! terminated JSON on fds 3 and 4, here two FIFOs), not with `--dump-dom` /
//! `--screenshot` and `--virtual-time-budget`: the viewer keeps an `EventSource` open, and
//! virtual time does not advance while a request is in flight, so those runs never finish
//! (a page with one open event stream hung for the whole 60 s allowed). Over the pipe the
//! test waits in real time, with deadlines, for what the page itself reports: the
//! `data-robots` / `data-landmarks` / `data-version` attributes the viewer writes on
//! `#status` after each frame it draws. It then checks the side panel in the DOM, that a
//! later map version reaches the page through the event stream (no polling in the page), and
//! saves a 1280 × 800 screenshot to `$CARGO_TARGET_TMPDIR/viewer/viewer.png`.
//!
//! Without Chromium on `PATH` the test prints `SKIPPED: chromium not installed` and passes.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, Link, RobotAgent};
use fleetmap_proto as proto;
use fleetmap_server::http_client::HttpClient;
use fleetmap_server::{Server, ServerConfig};
use serde_json::{Value, json};

/// Everything the browser does must be done within this.
const BROWSER_TIMEOUT: Duration = Duration::from_secs(60);

/// The viewer's first robot colour (`ROBOT_PALETTE[0]` in `server/assets/draw.js`).
const FIRST_ROBOT_RGB: [u8; 3] = [0xe6, 0x19, 0x4b];

fn find_on_path(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).flat_map(|dir| names.iter().map(move |n| dir.join(n))).find(|p| p.is_file())
}

/// A free TCP port on loopback: bind port 0, read the port, release it.
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().unwrap().port()
}

/// Headless Chromium with a DevTools session on one page. Killed when dropped.
struct Browser {
    child: Child,
    to_browser: std::fs::File,
    from_browser: mpsc::Receiver<Value>,
    next_id: u64,
    session: Option<String>,
    deadline: Instant,
    _dir: tempfile::TempDir,
}

impl Browser {
    /// Starts `chromium` with a fresh profile and the DevTools pipe on two FIFOs.
    fn launch(chromium: &Path, deadline: Instant) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let (to, from) = (dir.path().join("to-browser"), dir.path().join("from-browser"));
        for fifo in [&to, &from] {
            let status = Command::new("mkfifo").arg(fifo).status().expect("mkfifo runs");
            assert!(status.success(), "mkfifo {}", fifo.display());
        }
        let profile = dir.path().join("profile");
        // The shell puts the FIFOs on fds 3 (commands in) and 4 (replies out), then becomes
        // Chromium.
        let script = r#"exec "$0" "$@" 3<"$TO_BROWSER" 4>"$FROM_BROWSER""#;
        let child = Command::new("sh")
            .arg("-c")
            .arg(script)
            .arg(chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--window-size=1280,800",
                "--hide-scrollbars",
                "--remote-debugging-pipe",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("about:blank")
            .env("TO_BROWSER", &to)
            .env("FROM_BROWSER", &from)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromium starts");
        // Opened read-write, a FIFO does not wait for its other end (Linux), so a browser that
        // never starts cannot block the test: replies then just never come (see `call`).
        let open = |path: &Path| std::fs::OpenOptions::new().read(true).write(true).open(path).unwrap();
        let (to_browser, from) = (open(&to), open(&from));
        let (tx, from_browser) = mpsc::channel();
        std::thread::spawn(move || {
            let mut reader = BufReader::new(from);
            let mut message = Vec::new();
            while reader.read_until(0, &mut message).is_ok_and(|n| n > 0) {
                if message.last() == Some(&0) {
                    message.pop();
                }
                let Ok(value) = serde_json::from_slice::<Value>(&message) else { break };
                if tx.send(value).is_err() {
                    break;
                }
                message.clear();
            }
        });
        Self { child, to_browser, from_browser, next_id: 1, session: None, deadline, _dir: dir }
    }

    /// Sends `method` (to the attached page, once attached) and waits for its result.
    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let mut command = json!({"id": id, "method": method, "params": params});
        if let Some(session) = &self.session {
            command["sessionId"] = json!(session);
        }
        let mut bytes = serde_json::to_vec(&command).unwrap();
        bytes.push(0);
        self.to_browser.write_all(&bytes).unwrap();
        loop {
            let left = self.deadline.saturating_duration_since(Instant::now());
            let reply = self
                .from_browser
                .recv_timeout(left)
                .unwrap_or_else(|e| panic!("no reply to {method} from chromium within the deadline: {e}"));
            if reply["id"] == id {
                assert!(reply.get("error").is_none(), "{method} failed: {reply}");
                return reply["result"].clone();
            }
        }
    }

    /// Opens `url` in a new page and attaches to it.
    fn open(&mut self, url: &str) {
        let target = self.call("Target.createTarget", json!({"url": url}));
        let target_id = target["targetId"].as_str().expect("a target id").to_owned();
        let attached = self.call("Target.attachToTarget", json!({"targetId": target_id, "flatten": true}));
        self.session = Some(attached["sessionId"].as_str().expect("a session id").to_owned());
        self.call(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": false}),
        );
    }

    /// The value of the JavaScript `expression` in the page.
    fn evaluate(&mut self, expression: &str) -> Value {
        let result = self.call("Runtime.evaluate", json!({"expression": expression, "returnByValue": true}));
        result["result"]["value"].clone()
    }

    /// Evaluates `expression` every 100 ms until `done` accepts it; panics at the deadline.
    fn wait_for(&mut self, what: &str, expression: &str, done: impl Fn(&Value) -> bool) -> Value {
        loop {
            let value = self.evaluate(expression);
            if done(&value) {
                return value;
            }
            assert!(Instant::now() < self.deadline, "timed out waiting for {what}; last: {value}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Standard base64 (what `Page.captureScreenshot` returns).
fn base64_decode(text: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c:?}"),
    };
    let digits: Vec<u8> =
        text.bytes().filter(|&c| c != b'=' && !c.is_ascii_whitespace()).map(value).collect();
    let mut out = Vec::with_capacity(digits.len() * 3 / 4);
    for chunk in digits.chunks(4) {
        let n = chunk.iter().enumerate().fold(0u32, |n, (i, &d)| n | (u32::from(d) << (18 - 6 * i)));
        out.extend_from_slice(&n.to_be_bytes()[1..chunk.len()]);
    }
    out
}

#[test]
fn base64_decodes_the_rfc_4648_vectors() {
    for (plain, encoded) in [
        ("", ""),
        ("f", "Zg=="),
        ("fo", "Zm8="),
        ("foo", "Zm9v"),
        ("foob", "Zm9vYg=="),
        ("foobar", "Zm9vYmFy"),
    ] {
        assert_eq!(base64_decode(encoded), plain.as_bytes(), "{encoded}");
    }
}

/// What the page reports on `#status`.
const STATUS: &str = "JSON.stringify(document.getElementById('status').dataset)";

fn status_field(status: &Value, field: &str) -> u64 {
    let text = status.as_str().unwrap_or("{}");
    let parsed: Value = serde_json::from_str(text).unwrap_or_default();
    parsed[field].as_str().and_then(|s| s.parse().ok()).unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_shows_three_live_robots_and_their_map() {
    let Some(chromium) = find_on_path(&["chromium", "chromium-browser"]) else {
        println!("SKIPPED: chromium not installed (apt-get install chromium; .ci/run does it as root)");
        return;
    };

    let zenoh_port = free_port();
    let config = ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        ..ServerConfig::default()
    };
    let server = Server::start(&config).await.unwrap();
    let addr = server.http_addr();

    // Three robots map 30 simulated seconds at 30×, then keep re-sending their maps (as in
    // `demo`), so the map keeps getting new versions while the browser watches.
    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(3);
    scenario.duration_s = 30.0;
    scenario.validate().unwrap();
    let connect = [format!("tcp/127.0.0.1:{zenoh_port}")];
    let mut robots = Vec::new();
    for id in ["r1", "r2", "r3"] {
        let mut agent = RobotAgent::new(&scenario, scenario.seed, id, FilterKind::Ekf, 1).unwrap();
        let session = shell::open_client(shell::client_config(&connect).unwrap());
        let link = Link::spawn(session, proto::keys::DEFAULT_FLEET, id, Link::DEFAULT_CAPACITY);
        robots.push(tokio::spawn(async move {
            let options = DriveOptions { speed: 30.0, ..DriveOptions::default() };
            shell::drive(&mut agent, &link, &options).await.unwrap();
            let _ = shell::heartbeat(&mut agent, &link).await;
        }));
    }

    let mut http = HttpClient::connect(addr).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let landmarks = loop {
        let map = http.get("/api/v1/map", &[]).await.unwrap().json().unwrap();
        let (robots, landmarks) =
            (map["robots"].as_array().unwrap().len(), map["landmarks"].as_array().unwrap().len());
        if robots == 3 && landmarks > 0 {
            break landmarks;
        }
        assert!(Instant::now() < deadline, "the map never had 3 robots: {map}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    println!("server at http://{addr}/ has 3 robots and {landmarks} landmarks");

    let url = format!("http://{addr}/");
    let screenshot_path = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viewer").join("viewer.png");
    let (dom, first_version, later_version, screenshot) = tokio::task::spawn_blocking(move || {
        let mut browser = Browser::launch(&chromium, Instant::now() + BROWSER_TIMEOUT);
        browser.open(&url);
        let status = browser.wait_for("the first frame with 3 robots and landmarks", STATUS, |s| {
            status_field(s, "drawn") > 0 && status_field(s, "robots") == 3 && status_field(s, "landmarks") > 0
        });
        let first_version = status_field(&status, "version");
        // The robots' heartbeats make new versions: the page must draw a newer one, which it
        // only fetches when the event stream says so.
        let later = browser
            .wait_for("a newer map version drawn", STATUS, |s| status_field(s, "version") > first_version);
        let dom = browser.evaluate("document.documentElement.outerHTML");
        let shot = browser.call("Page.captureScreenshot", json!({"format": "png"}));
        let png = base64_decode(shot["data"].as_str().expect("screenshot data"));
        (dom.as_str().unwrap_or_default().to_owned(), first_version, status_field(&later, "version"), png)
    })
    .await
    .unwrap();
    println!("page drew version {first_version}, then {later_version}");

    // The side panel: one entry per robot, each live, and the event stream connected.
    for id in ["r1", "r2", "r3"] {
        assert_eq!(dom.matches(&format!("data-robot-id=\"{id}\"")).count(), 1, "{id} in\n{dom}");
    }
    assert_eq!(dom.matches("<li class=\"robot\"").count(), 3, "{dom}");
    assert_eq!(dom.matches("class=\"state live\"").count(), 3, "{dom}");
    assert!(dom.contains("<dd id=\"stream\" class=\"ok\">connected</dd>"), "{dom}");
    assert!(dom.contains("<dd id=\"health\" class=\"ok\">ok</dd>"), "{dom}");

    // The screenshot: a 1280 × 800 PNG with a real picture in it, robots included.
    std::fs::create_dir_all(screenshot_path.parent().unwrap()).unwrap();
    std::fs::write(&screenshot_path, &screenshot).unwrap();
    println!("screenshot: {}", screenshot_path.display());
    let decoder = png::Decoder::new(std::io::Cursor::new(&screenshot));
    let mut reader = decoder.read_info().expect("the screenshot is a PNG");
    let mut pixels = vec![0; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut pixels).unwrap();
    assert_eq!((frame.width, frame.height), (1280, 800));
    let channels = frame.color_type.samples();
    assert!(channels >= 3, "{:?}", frame.color_type);
    let rgb: Vec<[u8; 3]> =
        pixels[..frame.buffer_size()].chunks(channels).map(|p| [p[0], p[1], p[2]]).collect();
    let distinct: std::collections::HashSet<[u8; 3]> = rgb.iter().copied().collect();
    assert!(distinct.len() > 50, "only {} colours: not a drawn map", distinct.len());
    let first_robot = rgb.iter().filter(|&&p| p == FIRST_ROBOT_RGB).count();
    assert!(first_robot > 20, "{first_robot} pixels of r1's colour");

    for robot in robots {
        robot.abort();
    }
    server.shutdown().await.unwrap();
}

/// A server with a read token: the viewer opened at `/#token=…` loads the map and keeps the
/// event stream connected (the stream takes the token as `?access_token=`, every other
/// request as the header), the token leaves the address bar, and a tab without it says why
/// it shows nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_passes_a_read_token_from_the_page_fragment() {
    let Some(chromium) = find_on_path(&["chromium", "chromium-browser"]) else {
        println!("SKIPPED: chromium not installed (apt-get install chromium; .ci/run does it as root)");
        return;
    };
    const READ: &str = "viewer-read-token-0123456789abcdef0123";
    let zenoh_port = free_port();
    let config = ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        http_security: fleetmap_server::http_security::HttpSecurityConfig {
            read_token: Some(READ.into()),
            ..Default::default()
        },
        ..ServerConfig::default()
    };
    let server = Server::start(&config).await.unwrap();
    let addr = server.http_addr();

    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(1);
    scenario.duration_s = 20.0;
    scenario.validate().unwrap();
    let connect = [format!("tcp/127.0.0.1:{zenoh_port}")];
    let mut agent = RobotAgent::new(&scenario, scenario.seed, "r1", FilterKind::Ekf, 1).unwrap();
    let session = shell::open_client(shell::client_config(&connect).unwrap());
    let link = Link::spawn(session, proto::keys::DEFAULT_FLEET, "r1", Link::DEFAULT_CAPACITY);
    let robot = tokio::spawn(async move {
        let options = DriveOptions { speed: 20.0, ..DriveOptions::default() };
        shell::drive(&mut agent, &link, &options).await.unwrap();
        let _ = shell::heartbeat(&mut agent, &link).await;
    });

    let mut http = HttpClient::connect(addr).await.unwrap();
    assert_eq!(http.get("/api/v1/map", &[]).await.unwrap().status, 401);
    let authorization = format!("Bearer {READ}");
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let map =
            http.get("/api/v1/map", &[("Authorization", &authorization)]).await.unwrap().json().unwrap();
        if map["robots"].as_array().unwrap().len() == 1 && !map["landmarks"].as_array().unwrap().is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "the map never had its robot: {map}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let base = format!("http://{addr}/");
    let (with_token, address_bar, without_token) = tokio::task::spawn_blocking(move || {
        let mut browser = Browser::launch(&chromium, Instant::now() + BROWSER_TIMEOUT);
        browser.open(&format!("{base}#token={READ}"));
        browser.wait_for("a frame with the robot", STATUS, |s| {
            status_field(s, "drawn") > 0 && status_field(s, "robots") == 1 && status_field(s, "landmarks") > 0
        });
        browser.wait_for(
            "the event stream connected",
            "document.getElementById('stream').textContent",
            |s| s.as_str() == Some("connected"),
        );
        let with_token = browser.evaluate("document.documentElement.outerHTML");
        let address_bar = browser.evaluate("location.href");
        // A new browser (fresh profile: no sessionStorage) without the fragment.
        drop(browser);
        let mut browser = Browser::launch(&chromium, Instant::now() + BROWSER_TIMEOUT);
        browser.open(&base);
        let without_token = browser.wait_for(
            "the page saying it needs a token",
            "document.getElementById('stream').textContent",
            |s| s.as_str().is_some_and(|t| t.contains("needs a read token")),
        );
        (with_token.as_str().unwrap_or_default().to_owned(), address_bar, without_token)
    })
    .await
    .unwrap();
    assert!(with_token.contains("data-robot-id=\"r1\""), "{with_token}");
    assert!(with_token.contains("<dd id=\"stream\" class=\"ok\">connected</dd>"), "{with_token}");
    assert_eq!(
        address_bar.as_str(),
        Some(format!("http://{addr}/").as_str()),
        "the token left the address bar"
    );
    println!("without the token the page says: {without_token}");

    robot.abort();
    server.shutdown().await.unwrap();
}
