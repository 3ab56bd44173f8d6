//! The operator's console on a running daemon: the stream, `/stats`, tuning mid-run
//! (validated like the file, token-guarded, in force from the next interval), clients
//! that never read, and the page in a real browser (headless Chromium over WebDriver).

use crate::common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{beam_config, evompc, kill, output_ok, read_rows, scratch};
use evompc::console::client::{request, request_typed};
use evompc::console::Listen;
use serde_json::Value;

const TOKEN: &str = "test-token-0123456789abcdef";

/// config/beam-lab.toml with a console at `listen`, a token, and three tunable keys.
fn console_config(name: &str, listen: &str) -> (PathBuf, PathBuf) {
    console_config_with(name, listen, "")
}

/// [`console_config`] with `daemon_extra` lines in `[daemon]`.
fn console_config_with(name: &str, listen: &str, daemon_extra: &str) -> (PathBuf, PathBuf) {
    let (cfg, log) = beam_config(name, daemon_extra);
    let token = scratch(&format!("{name}.token"));
    std::fs::write(&token, TOKEN).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let text = std::fs::read_to_string(&cfg).unwrap().replace(
        "output = \"theta\"\nreference = 0.0\n",
        "output = \"theta\"\nreference = 0.0\nweight = 1.0\n",
    );
    let text = format!(
        "{text}\n[console]\nlisten = \"{listen}\"\ntoken_file = \"{}\"\n\n[console.tune]\n\
         \"mpc.track[0].weight\" = [0.0, 10.0]\n\"mpc.ea.sigma\" = [-1.0, 1.0]\n\
         \"daemon.max_generations\" = [1, 1000]\n",
        token.display()
    );
    std::fs::write(&cfg, text).unwrap();
    (cfg, log)
}

/// A TCP port nobody listens on right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start(cfg: &Path, seconds: &str, telemetry: &Path, stats: &Path) -> Child {
    evompc()
        .args(["run", "--config"])
        .arg(cfg)
        .args(["--duration", seconds, "--telemetry"])
        .arg(telemetry)
        .arg("--stats-json")
        .arg(stats)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn get_json(to: &Listen, path: &str) -> Value {
    let r = request(to, "GET", path, None, "").unwrap();
    assert_eq!(r.status, 200, "{path}: {}", r.body);
    serde_json::from_str(&r.body).unwrap()
}

/// Waits until the daemon's console answers and its servo has ticked.
fn wait_live(to: &Listen, child: &mut Child) {
    let t0 = Instant::now();
    loop {
        if let Ok(r) = request(to, "GET", "/stats", None, "") {
            let v: Value = serde_json::from_str(&r.body).unwrap_or_default();
            if v["servo"]["ticks"].as_u64().unwrap_or(0) > 100 {
                return;
            }
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the daemon exited early: {status}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the console never came up"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A daemon running `seconds` with its console on a Unix socket, once it is live.
struct Live {
    to: Listen,
    cfg: PathBuf,
    sock: PathBuf,
    log: PathBuf,
    telemetry: PathBuf,
    stats: PathBuf,
    child: Child,
}

fn live_on_socket(name: &str, seconds: &str) -> Live {
    let sock = scratch(&format!("{name}.sock"));
    let to = Listen::Unix(sock.clone());
    let (cfg, log) = console_config(name, &sock.display().to_string());
    let telemetry = scratch(&format!("{name}.csv"));
    let stats = scratch(&format!("{name}-stats.json"));
    let mut child = start(&cfg, seconds, &telemetry, &stats);
    wait_live(&to, &mut child);
    Live {
        to,
        cfg,
        sock,
        log,
        telemetry,
        stats,
        child,
    }
}

fn tune(to: &Listen, token: &str, body: &str) -> (u16, Value) {
    let r = request(to, "POST", "/tune", Some(token), body).unwrap();
    (r.status, serde_json::from_str(&r.body).unwrap_or_default())
}

fn finish(child: Child) -> String {
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(0), "{err}");
    err
}

#[test]
fn tuning_mid_run_is_validated_like_the_file_and_in_force_from_the_next_interval() {
    let Live {
        to,
        cfg,
        sock,
        log,
        telemetry,
        stats,
        child,
    } = live_on_socket("tune", "6");

    // A stream gives the schema, then rows in its columns.
    let schema = get_json(&to, "/schema");
    let columns = schema["columns"].as_array().unwrap().len();
    assert_eq!(schema["columns"][columns - 2], "tuning");
    assert_eq!(schema["columns"][columns - 1], "late");
    assert_eq!(schema["tuning"], "token");
    let mut stream = std::os::unix::net::UnixStream::connect(&sock).unwrap();
    write!(stream, "GET /events HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut lines = BufReader::new(stream).lines();
    let mut rows = 0;
    while rows < 3 {
        let line = lines.next().unwrap().unwrap();
        if let Some(data) = line.strip_prefix("data: [") {
            if data.starts_with(|c: char| c.is_ascii_digit() || c == '-') {
                rows += 1;
                assert_eq!(data.split(',').count(), columns, "{line}");
            }
        }
    }

    // Refusals: a wrong token, a key outside the subset, a value outside the file's
    // limits, and one the file itself refuses, with the file's own error text.
    let (code, v) = tune(&to, "wrong-token-0123456789", "mpc.track[0].weight=2");
    assert_eq!(code, 401, "{v}");
    let refused = |body: &str, why: &str| {
        let (code, v) = tune(&to, TOKEN, body);
        assert_eq!(code, 400, "{body}: {v}");
        let error = v["error"].as_str().unwrap_or_default();
        assert!(error.contains(why), "{body}: {error}");
    };
    refused("mpc.interval=3", "cannot change while the daemon runs");
    refused("mpc.track[0].weight=11", "must be within [0, 10]");
    refused(
        "mpc.track[0].wieght=2",
        "cannot change while the daemon runs",
    );
    refused("mpc.track[0].weight", "expected KEY=VALUE");
    let (code, v) = tune(&to, TOKEN, "mpc.ea.sigma=-0.5");
    assert_eq!(code, 400);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("sigma = 0.001", "sigma = -0.5");
    let file_error = evompc::config::Config::parse(&text, &cfg)
        .unwrap_err()
        .to_string();
    assert_eq!(v["error"], file_error.as_str(), "the file's error text");
    assert!(file_error.contains("key `mpc.ea.sigma`"), "{file_error}");

    // Accepted: in force from the next interval boundary.
    let (code, v) = tune(&to, TOKEN, "mpc.track[0].weight=2.5\nmpc.ea.sigma=0.004");
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["revision"], 1);
    let t0 = Instant::now();
    let applied_t = loop {
        let s = get_json(&to, "/stats");
        if s["tuning"]["applied_revision"] == 1 {
            assert_eq!(s["tuning"]["values"]["mpc.track[0].weight"], 2.5);
            assert_eq!(s["tuning"]["values"]["mpc.ea.sigma"], 0.004);
            break s["tuning"]["history"][0]["applied_t"].as_f64().unwrap();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "never applied: {}",
            s["tuning"]
        );
        std::thread::sleep(Duration::from_millis(50));
    };

    // `status` and `tune --save` through the command line.
    let addr = sock.display().to_string();
    let out = evompc()
        .args(["status", "--connect", &addr])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("revision 1 in force"),
        "{text}"
    );
    let saved = scratch("tune-saved.toml");
    output_ok(
        evompc()
            .args(["tune", "--connect", &addr, "--save"])
            .arg(&saved),
    );
    let saved_cfg = evompc::config::Config::load(&saved).unwrap();
    let evompc::config::ControllerSpec::Mpc(m) = saved_cfg.controller() else {
        panic!("an MPC configuration")
    };
    assert_eq!(m.cost.track[0].weight, 2.5);
    // The token from a file, through the command line.
    let token_file = scratch("tune-cli.token");
    std::fs::write(&token_file, TOKEN).unwrap();
    let out = output_ok(
        evompc()
            .args(["tune", "--connect", &addr, "--token-file"])
            .arg(&token_file)
            .arg("daemon.max_generations=300"),
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("daemon.max_generations: 400 -> 300"));

    let err = finish(child);
    assert!(err.contains("tuning revision 1 in force from t ="), "{err}");
    // Telemetry: revision 0 before the boundary it took effect at, 1 from there on.
    let (header, rows) = read_rows(&telemetry);
    let col = header.iter().position(|c| c == "tuning").unwrap();
    let first = rows
        .iter()
        .position(|r| r[col] >= 1.0)
        .expect("rows after the change");
    assert!(rows[..first].iter().all(|r| r[col] == 0.0));
    assert!(
        rows[first][0] >= applied_t - 1e-9,
        "{} vs {applied_t}",
        rows[first][0]
    );
    // The plan from that boundary's snapshot plays from the next boundary, T_c = 80 ms
    // on: later only when that plan missed its deadline (a loaded host), which the miss
    // log then says.
    let log = std::fs::read_to_string(&log).unwrap();
    let first_t = rows[first][0];
    if first_t > applied_t + 0.08 + 1e-9 {
        let missed = log
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .filter(|v| v["kind"] == "late_plan" || v["kind"] == "plan_exhausted")
            .any(|v| {
                let t = v["t"].as_f64().unwrap_or(-1.0);
                t >= applied_t - 1e-9 && t <= first_t + 1e-9
            });
        assert!(
            missed,
            "in force at {first_t} s, more than one interval after the boundary {applied_t} s, with no missed plan in between: {log}"
        );
    }
    // The miss log and the final statistics record it.
    let tuned: Vec<Value> = log
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == "tune")
        .collect();
    assert_eq!(tuned.len(), 2, "{log}");
    assert_eq!(tuned[0]["changes"][0]["old"], 1.0);
    assert_eq!(tuned[0]["changes"][0]["new"], 2.5);
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert_eq!(s["tuning"]["applied_revision"], 2);
}

#[test]
fn twenty_readers_and_one_that_never_reads_cost_the_servo_nothing() {
    // Long enough that 21 clients connect before it ends on a loaded host (5 s once
    // ran out while the test still waited for them, and the socket was gone).
    let Live {
        to,
        sock,
        stats,
        child,
        ..
    } = live_on_socket("many", "10");
    // One client that subscribes and never reads a byte.
    let mut stalled = std::os::unix::net::UnixStream::connect(&sock).unwrap();
    write!(stalled, "GET /events HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let readers: Vec<_> = (0..20)
        .map(|_| {
            let sock = sock.clone();
            std::thread::spawn(move || {
                let mut s = std::os::unix::net::UnixStream::connect(&sock).unwrap();
                write!(s, "GET /events HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
                // The rows seen, and the time of the last: the stream runs to the run's end.
                let (mut n, mut last_t, mut row_next) = (0usize, f64::NAN, false);
                for l in BufReader::new(s).lines().map_while(Result::ok) {
                    if row_next {
                        let v: Vec<Value> =
                            serde_json::from_str(l.trim_start_matches("data: ")).unwrap();
                        last_t = v[0].as_f64().unwrap();
                    }
                    row_next = l == "event: row";
                    n += usize::from(row_next);
                }
                (n, last_t)
            })
        })
        .collect();
    let t0 = Instant::now();
    while get_json(&to, "/stats")["console"]["clients"] != 21 {
        assert!(t0.elapsed() < Duration::from_secs(4), "21 clients connect");
        std::thread::sleep(Duration::from_millis(50));
    }
    // The servo thread under the tracer while twenty clients stream and one stalls: it
    // never waits on a futex, so nothing of the console (its hub's lock, its queues, the
    // server's thread) ever holds it up.
    let servo_waits = common::strace_available().then(|| {
        let tid = common::servo_tid(child.id()).expect("the servo thread is named evompc-servo");
        let trace = scratch("many.trace");
        common::strace_for(child.id(), "2.5", "futex", &trace);
        common::futex_calls(&trace, tid).0
    });
    finish(child);
    let seen: Vec<(usize, f64)> = readers.into_iter().map(|r| r.join().unwrap()).collect();
    let counts: Vec<usize> = seen.iter().map(|c| c.0).collect();
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let rows = s["telemetry_rows"].as_u64().unwrap() as usize;
    for (_, last_t) in &seen {
        assert_eq!(
            Some(*last_t),
            s["last_row_t"].as_f64(),
            "every stream ends with the run's final row"
        );
    }
    // Every reader saw most of the run's rows; the stalled one cost dropped messages of
    // its own, never an event of the servo's ring and never a tick.
    for c in &counts {
        assert!(
            *c * 2 >= rows,
            "a reader got {c} of {rows} rows: {counts:?}"
        );
    }
    assert_eq!(s["events_dropped"], 0, "the logger kept up");
    assert_eq!(
        s["console"]["clients"], 21,
        "the stalled client was kept, not waited for"
    );
    if let Some(waits) = servo_waits {
        assert!(waits.is_empty(), "the servo thread waited: {waits:?}");
    }
    drop(stalled);
}

#[test]
fn a_console_is_loopback_only_unless_asked_and_its_token_is_the_service_users() {
    let (cfg, _) = console_config("remote", "0.0.0.0:8642");
    let out = evompc().arg("check-config").arg(&cfg).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        err.contains("key `console.listen`") && err.contains("remote = true"),
        "{err}"
    );
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(
        &cfg,
        text.replace("[console]\n", "[console]\nremote = true\n"),
    )
    .unwrap();
    assert!(evompc()
        .arg("check-config")
        .arg(&cfg)
        .status()
        .unwrap()
        .success());
    // A token others can read is refused before anything is armed.
    let (cfg, _) = console_config("perm", "127.0.0.1:1");
    use std::os::unix::fs::PermissionsExt;
    let token = scratch("perm.token");
    std::fs::write(&token, TOKEN).unwrap();
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o644)).unwrap();
    let out = evompc()
        .args(["run", "--duration", "1", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("chmod 600") && !err.contains("armed"), "{err}");
    // A key outside the tunable subset is refused in the file already.
    let (cfg, _) = console_config("subset", "127.0.0.1:1");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(
        &cfg,
        format!("{text}\"timing.servo_period\" = [0.001, 0.002]\n"),
    )
    .unwrap();
    let out = evompc().arg("check-config").arg(&cfg).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot change while the daemon runs"), "{err}");
}

/// A WebDriver session on a headless Chromium.
struct Browser {
    driver: Child,
    at: Listen,
    session: String,
}

impl Browser {
    fn open() -> Option<Browser> {
        if !common::available(
            "chromium and chromedriver",
            common::has_command("chromedriver") && common::has_command("chromium"),
        ) {
            return None;
        }
        let port = free_port();
        let driver = Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let at = Listen::Tcp(format!("127.0.0.1:{port}").parse().unwrap());
        let caps = r#"{"capabilities":{"alwaysMatch":{"goog:chromeOptions":{"args":
            ["--headless","--no-sandbox","--disable-gpu","--window-size=1400,1000"]}}}}"#;
        let t0 = Instant::now();
        let session = loop {
            if let Ok(r) = request_typed(&at, "POST", "/session", None, ("application/json", caps))
            {
                let v: Value = serde_json::from_str(&r.body).unwrap_or_default();
                if let Some(id) = v["value"]["sessionId"].as_str() {
                    break id.to_string();
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "chromedriver did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        };
        Some(Browser {
            driver,
            at,
            session,
        })
    }

    fn call(&self, method: &str, path: &str, body: &str) -> Value {
        let path = format!("/session/{}{path}", self.session);
        let r = request_typed(&self.at, method, &path, None, ("application/json", body)).unwrap();
        serde_json::from_str(&r.body).unwrap()
    }

    fn script(&self, js: &str) -> Value {
        let body = serde_json::json!({"script": js, "args": []}).to_string();
        self.call("POST", "/execute/sync", &body)["value"].clone()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let path = format!("/session/{}", self.session);
        let _ = request(&self.at, "DELETE", &path, None, "");
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

#[test]
fn the_page_in_a_real_browser_plots_the_run_as_it_happens_and_tunes_it() {
    let Some(browser) = Browser::open() else {
        return;
    };
    let port = free_port();
    let (cfg, _) = console_config("page", &format!("127.0.0.1:{port}"));
    let (telemetry, stats) = (scratch("page.csv"), scratch("page-stats.json"));
    let mut child = start(&cfg, "30", &telemetry, &stats);
    let to = Listen::Tcp(format!("127.0.0.1:{port}").parse().unwrap());
    wait_live(&to, &mut child);
    let url = serde_json::json!({ "url": format!("http://127.0.0.1:{port}/") }).to_string();
    browser.call("POST", "/url", &url);
    let count = |what: &str| -> u64 {
        browser
            .script(&format!(
                "return Number(document.body.dataset.{what} || 0);"
            ))
            .as_u64()
            .unwrap_or(0)
    };
    let t0 = Instant::now();
    while count("points") == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no rows reached the page"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (rows, plans) = (count("points"), count("planEvents"));
    std::thread::sleep(Duration::from_secs(2));
    let shot = browser.call("GET", "/screenshot", "");
    let (rows_later, plans_later) = (count("points"), count("planEvents"));
    // 2 s at T_s = 40 ms is 50 rows and 25 plans; the page must have taken most.
    assert!(
        rows_later >= rows + 30,
        "rows plotted: {rows} then {rows_later}"
    );
    assert!(
        plans_later >= plans + 15,
        "plans plotted: {plans} then {plans_later}"
    );
    // Tracked output, inner loop, input, setpoint, α, J, generations, slack, latency, misses.
    let charts = browser.script("return document.querySelectorAll('.uplot').length;");
    assert_eq!(charts.as_u64(), Some(10), "every panel drew a chart");
    let state = browser.script("return document.getElementById('state').textContent;");
    assert_eq!(state, "live");
    // With no cursor on a plot its legend reads the newest values, not "--".
    let legend = browser.script(
        "return [...document.querySelectorAll('.uplot')[0].querySelectorAll('.u-legend .u-series .u-value')].map((v) => v.textContent);",
    );
    let legend: Vec<&str> = legend
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(
        legend.len() == 2 && legend.iter().all(|v| v.parse::<f64>().is_ok()),
        "the tracked output's legend: {legend:?}"
    );
    use base64::Engine;
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot["value"].as_str().unwrap())
        .unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let out = scratch("console-page.png");
    std::fs::write(&out, &png).unwrap();
    // EVOMPC_SCREENSHOT_DIR=docs/console retakes the documentation's screenshots.
    if let Some(dir) = std::env::var_os("EVOMPC_SCREENSHOT_DIR") {
        std::fs::write(Path::new(&dir).join("page.png"), &png).unwrap();
    }
    // The page's own tuning controls: a weight, the token, Apply.
    browser.script(&format!(
        "document.getElementById('token').value = '{TOKEN}';
         document.querySelector('#tune-table input[data-key=\"mpc.track[0].weight\"]').value = '4';
         document.getElementById('apply').click(); return true;"
    ));
    let t0 = Instant::now();
    loop {
        let said = browser.script("return document.getElementById('tune-result').textContent;");
        // The page's answer, or already the stream's word that it was applied, which
        // replaces it as soon as the next interval boundary passes.
        let said = said.as_str().unwrap_or_default();
        if said.starts_with("accepted: revision 1 ")
            || said.starts_with("applied revision 1 at t = ")
        {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the page's tuning: {said}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let t0 = Instant::now();
    while get_json(&to, "/stats")["tuning"]["applied_revision"] != 1 {
        assert!(t0.elapsed() < Duration::from_secs(5), "never applied");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        get_json(&to, "/stats")["tuning"]["values"]["mpc.track[0].weight"],
        4.0
    );
    drop(browser);
    kill(&child, libc::SIGTERM);
    finish(child);
}

/// A process's resident memory and thread count, from /proc.
fn rss_kib_and_threads(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("Threads:"))
}

/// Sends `head` (and `body`) on a fresh connection and reads the status line.
fn raw_status(port: u16, head: &[u8], body: &[u8]) -> String {
    use std::io::Read;
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    // The server may answer before it has read everything; what it does not read it
    // discards, so the writes go through either way.
    let _ = s.write_all(head).and_then(|()| s.write_all(body));
    let mut reply = Vec::new();
    let _ = s.read_to_end(&mut reply);
    String::from_utf8_lossy(&reply)
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

#[test]
fn idle_sockets_cost_no_thread_and_oversized_requests_are_refused_whole() {
    // A thousand sockets need more descriptors than a test process may have by default.
    // SAFETY: getrlimit/setrlimit on this process's own limit, raised to its hard cap.
    unsafe {
        let mut l = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        libc::getrlimit(libc::RLIMIT_NOFILE, &mut l);
        l.rlim_cur = l.rlim_max.min(8192);
        libc::setrlimit(libc::RLIMIT_NOFILE, &l);
    }
    let port = free_port();
    let (cfg, _log) = console_config("bounded", &format!("127.0.0.1:{port}"));
    let (tel, st) = (scratch("bounded.csv"), scratch("bounded.json"));
    let mut child = start(&cfg, "40", &tel, &st);
    let to = Listen::Tcp(format!("127.0.0.1:{port}").parse().unwrap());
    wait_live(&to, &mut child);
    let (rss0, threads0) = rss_kib_and_threads(child.id());
    let idle: Vec<_> = (0..1000)
        .filter_map(|_| std::net::TcpStream::connect(("127.0.0.1", port)).ok())
        .collect();
    assert!(idle.len() >= 900, "{} connections opened", idle.len());
    std::thread::sleep(Duration::from_secs(1));
    let (rss1, threads1) = rss_kib_and_threads(child.id());
    assert_eq!(threads1, threads0, "an idle socket costs no thread");
    assert!(
        rss1 < rss0 + 20 * 1024,
        "1000 idle connections took RSS from {rss0} to {rss1} KiB"
    );
    drop(idle);
    // The slots the idle sockets held are free again once their peers have gone.
    std::thread::sleep(Duration::from_millis(300));

    let big = format!(
        "GET /stats HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
        "a".repeat(1 << 20)
    );
    let status = raw_status(port, big.as_bytes(), b"");
    assert!(status.contains(" 431 "), "a 1 MB header: {status}");

    // weight = 999 past the 64 KiB mark of a 10 MB body: refused whole, nothing applied.
    let mut body = "mpc.track[0].weight = 9\n".to_string();
    body.push_str(&"#".repeat(70 << 10));
    body.push_str("\nmpc.track[0].weight = 999\n");
    body.push_str(&" ".repeat(10 << 20));
    let head = format!(
        "POST /tune HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n\
         Content-Length: {}\r\n\r\n",
        body.len()
    );
    let status = raw_status(port, head.as_bytes(), body.as_bytes());
    assert!(status.contains(" 413 "), "a 10 MB body: {status}");
    let s = get_json(&to, "/stats");
    assert_eq!(s["tuning"]["values"]["mpc.track[0].weight"], 1.0, "{s}");
    assert!(
        s["console"]["connections_refused"].as_u64().unwrap() > 0,
        "{}",
        s["console"]
    );
    kill(&child, libc::SIGTERM);
    finish(child);
}

/// Waits up to `secs` for `js` (an expression) to be true in the page; its last value.
fn wait_for(browser: &Browser, js: &str, secs: u64, what: &str) {
    let t0 = Instant::now();
    loop {
        if browser.script(&format!("return !!({js});")) == Value::Bool(true) {
            return;
        }
        let state = browser.script("return document.getElementById('state').textContent;");
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "{what}: never true ({js}); state {state}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn the_page_keeps_a_zoom_sends_only_edits_shows_the_stop_resets_on_a_restart_and_raises_alarms() {
    let Some(browser) = Browser::open() else {
        return;
    };
    let port = free_port();
    let to = Listen::Tcp(format!("127.0.0.1:{port}").parse().unwrap());
    let (cfg, _) = console_config("states", &format!("127.0.0.1:{port}"));
    let (telemetry, stats) = (scratch("states.csv"), scratch("states.json"));
    let mut child = start(&cfg, "12", &telemetry, &stats);
    wait_live(&to, &mut child);
    let url = serde_json::json!({ "url": format!("http://127.0.0.1:{port}/") }).to_string();
    browser.call("POST", "/url", &url);
    wait_for(
        &browser,
        "Number(document.body.dataset.points) > 25",
        20,
        "rows",
    );

    // A zoom made with the mouse survives five seconds of live updates.
    let first_plot = || -> Vec<f64> {
        let r = browser.script(
            "const b = document.querySelector('.uplot .u-over').getBoundingClientRect();
             return [b.left, b.top, b.width, b.height];",
        );
        r.as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let plot_at = first_plot();
    let r = &plot_at;
    let (y, x0, x1) = (r[1] + r[3] / 2.0, r[0] + r[2] * 0.3, r[0] + r[2] * 0.6);
    let drag = serde_json::json!({"actions": [{"type": "pointer", "id": "mouse",
        "parameters": {"pointerType": "mouse"}, "actions": [
            {"type": "pointerMove", "duration": 0, "x": x0 as i64, "y": y as i64},
            {"type": "pointerDown", "button": 0},
            {"type": "pointerMove", "duration": 200, "x": x1 as i64, "y": y as i64},
            {"type": "pointerUp", "button": 0}]}]});
    browser.call("POST", "/actions", &drag.to_string());
    wait_for(
        &browser,
        "document.body.dataset.zoomed === 'true'",
        5,
        "the zoom",
    );
    let scale = "const s = plots[0].u.scales.x; return [s.min, s.max];";
    let before = browser.script(scale);
    let rows_before = browser.script("return Number(document.body.dataset.points);");
    std::thread::sleep(Duration::from_secs(5));
    assert_eq!(
        browser.script(scale),
        before,
        "the zoom after 5 s of updates"
    );
    let rows_after = browser.script("return Number(document.body.dataset.points);");
    assert!(
        rows_after.as_u64() > rows_before.as_u64(),
        "no updates came"
    );
    browser.script("document.getElementById('unzoom').click(); return 0;");

    // Apply without an edit sends nothing; the server refuses a no-op change anyway.
    browser.script(&format!(
        "document.getElementById('token').value = '{TOKEN}';
         document.getElementById('apply').click(); return 0;"
    ));
    let said = browser.script("return document.getElementById('tune-result').textContent;");
    assert_eq!(said, "nothing changed: no request sent");
    assert_eq!(
        browser.script("return document.body.dataset.tunesSent;"),
        "0"
    );
    let r = request(&to, "POST", "/tune", Some(TOKEN), "mpc.track[0].weight=1.0").unwrap();
    assert_ne!(r.status, 200, "{}", r.body);
    assert!(
        r.body.contains("already 1: nothing to change"),
        "{}",
        r.body
    );
    assert_eq!(get_json(&to, "/stats")["tuning"]["applied_revision"], 0);

    // An edit is sent alone, said in words, and shows in the Configuration panel.
    browser.script(
        "document.querySelector('#tune-table input[data-key=\"mpc.track[0].weight\"]').value = '4';
         document.getElementById('apply').click(); return 0;",
    );
    wait_for(
        &browser,
        "/^(accepted: revision 1 \\(mpc.track\\[0\\].weight → 4\\)|applied revision 1 at t = )/.test(document.getElementById('tune-result').textContent)",
        10,
        "the tune's answer",
    );
    assert_eq!(
        browser.script("return document.body.dataset.tunesSent;"),
        "1"
    );
    wait_for(
        &browser,
        "/weight = 4\\b/.test(document.getElementById('config-text').textContent)",
        10,
        "the tuned configuration",
    );

    // The mouse still rests on the first plot while rows arrive and the axes move under
    // it: every panel's cursor stays at one time, the one the header reads. Nothing the
    // run did (a tune, misses raising alarms on a loaded machine) moved the plot.
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(
        first_plot()[1],
        plot_at[1],
        "the first plot moved down under the mouse"
    );
    let cursors = browser.script(
        "const ts = plots.filter((p) => p.u.cursor.left >= 0).map((p) => p.u.posToVal(p.u.cursor.left, 'x'));
         const head = parseFloat(document.getElementById('cursor').textContent.replace('cursor t = ', ''));
         return [plots.length, ts.length, Math.max(...ts) - Math.min(...ts), Math.abs(head - ts[0])];",
    );
    let c: Vec<f64> = cursors
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap_or(f64::NAN))
        .collect();
    assert_eq!(c[0], c[1], "a panel without the cursor: {cursors}");
    assert!(c[2] < 0.1, "the panels' cursors disagree by {} s", c[2]);
    assert!(c[3] < 0.1, "the header's cursor time is off by {} s", c[3]);

    // The end of the run: its reason, not "disconnected".
    wait_for(
        &browser,
        "document.getElementById('state').textContent.startsWith('stopped: ')",
        30,
        "the stopped state",
    );
    finish(child);
    std::thread::sleep(Duration::from_millis(2500));
    let state = browser.script("return document.getElementById('state').textContent;");
    assert!(
        state.as_str().unwrap().contains("duration"),
        "after the console closed: {state}"
    );
    // The statistics are the run's final figures, the ones the stats file holds.
    let final_stats: Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let shown = browser.script(
        "const r = [...document.querySelectorAll('#stats tr')].find((r) => r.cells[0].textContent === 'servo ticks');
         return Number(r.cells[1].textContent);",
    );
    assert_eq!(
        shown, final_stats["servo"]["ticks"],
        "the stopped page's servo ticks"
    );
    let stop_shot = browser.call("GET", "/screenshot", "");
    let rows_of_first = browser.script("return Number(document.body.dataset.points);");

    // A new run on the same address, one whose optimizer starves from t = 1 s: the page
    // starts afresh and raises the plan-health alarm. It runs until the SIGTERM below, so
    // the page can still be opened on it under a loaded machine.
    let (cfg, _) = console_config_with(
        "states-b",
        &format!("127.0.0.1:{port}"),
        "optimizer_delay = 0.25\noptimizer_delay_after = 1.0\nmax_bad_intervals = 4\nfallback = \"pd\"",
    );
    let (telemetry, stats) = (scratch("states-b.csv"), scratch("states-b.json"));
    let mut child = start(&cfg, "30", &telemetry, &stats);
    wait_live(&to, &mut child);
    wait_for(
        &browser,
        "document.getElementById('state').textContent === 'live'",
        15,
        "live again",
    );
    let rows_now = browser.script("return Number(document.body.dataset.points);");
    assert!(
        rows_now.as_u64() < rows_of_first.as_u64(),
        "the rows of the first run are gone: {rows_now} against {rows_of_first}"
    );
    assert_eq!(
        browser.script("return document.getElementById('history').children.length;"),
        0
    );
    assert_eq!(
        browser.script("return document.getElementById('revision').textContent;"),
        "0"
    );
    wait_for(
        &browser,
        "document.getElementById('alarm').className === 'active' && /plan health/.test(document.getElementById('alarm-text').textContent)",
        15,
        "the plan-health alarm",
    );
    assert_eq!(
        first_plot()[1],
        plot_at[1],
        "the alarm moved the plots down"
    );
    let alarm_shot = browser.call("GET", "/screenshot", "");
    use base64::Engine;
    for (name, shot) in [
        ("console-stopped.png", &stop_shot),
        ("console-alarm.png", &alarm_shot),
    ] {
        let png = base64::engine::general_purpose::STANDARD
            .decode(shot["value"].as_str().unwrap())
            .unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        std::fs::write(scratch(name), &png).unwrap();
        if let Some(dir) = std::env::var_os("EVOMPC_SCREENSHOT_DIR") {
            let doc_name = name.strip_prefix("console-").unwrap_or(name);
            std::fs::write(Path::new(&dir).join(doc_name), &png).unwrap();
        }
    }

    // A page opened on a run that already missed deadlines raises the alarm at once, by
    // the run's time (not at t = 0, where nothing happened).
    browser.call("POST", "/url", &url);
    wait_for(
        &browser,
        "/by t = [1-9][0-9]*\\.[0-9]{2} s: [0-9]+ deadline miss\\(es\\) before this page opened/.test(document.getElementById('alarm-list').textContent)",
        10,
        "the alarm for misses before the page opened",
    );

    // At 800 px the page is one column, scrolls only down, and each plot fills its panel.
    let rect = serde_json::json!({"width": 800, "height": 1000}).to_string();
    browser.call("POST", "/window/rect", &rect);
    wait_for(
        &browser,
        "window.innerWidth <= 800 && Math.abs(plots[0].u.width - document.querySelector('#plots .panel').clientWidth) < 30",
        5,
        "the plots resized to the narrow window",
    );
    let layout = browser.script(
        "const d = document.documentElement;
         const lefts = new Set([...document.querySelectorAll('#plots .panel')].map((p) => Math.round(p.getBoundingClientRect().left)));
         const plots = document.getElementById('plots').getBoundingClientRect();
         const aside = document.querySelector('aside').getBoundingClientRect();
         return [d.scrollWidth - d.clientWidth, lefts.size, aside.top >= plots.bottom, aside.right <= d.clientWidth];",
    );
    assert_eq!(
        layout,
        serde_json::json!([0, 1, true, true]),
        "at 800 px: [sideways overflow, columns of plots, statistics below the plots, statistics inside the page]"
    );
    // The cursor readout appearing does not rewrap the scope bar and move the plots.
    browser.script("window.scrollTo(0, 0); return 0;");
    let narrow = first_plot();
    let hover = serde_json::json!({"actions": [{"type": "pointer", "id": "mouse",
        "parameters": {"pointerType": "mouse"}, "actions": [
            {"type": "pointerMove", "duration": 0, "x": 5, "y": 5},
            {"type": "pointerMove", "duration": 100,
             "x": (narrow[0] + narrow[2] / 2.0) as i64, "y": (narrow[1] + narrow[3] / 2.0) as i64}]}]});
    browser.call("POST", "/actions", &hover.to_string());
    wait_for(
        &browser,
        "document.getElementById('cursor').textContent.startsWith('cursor t = ')",
        5,
        "the cursor readout at 800 px",
    );
    assert_eq!(
        first_plot()[1],
        narrow[1],
        "the cursor readout moved the plots at 800 px"
    );

    // The daemon gone: an Apply says so in words; a non-JSON answer (a proxy's 503) too.
    kill(&child, libc::SIGTERM);
    finish(child);
    wait_for(
        &browser,
        "document.getElementById('state').textContent.startsWith('stopped: ')",
        15,
        "the second run's stop",
    );
    std::thread::sleep(Duration::from_millis(2000));
    let apply =
        "document.querySelector('#tune-table input[data-key=\"mpc.track[0].weight\"]').value = '5';
         document.getElementById('apply').click(); return 0;";
    browser.script(apply);
    wait_for(
        &browser,
        "/^not sent: the daemon did not answer \\(.+\\); is it running\\?$/.test(document.getElementById('tune-result').textContent)",
        10,
        "the network error in words",
    );
    let proxy = std::net::TcpListener::bind(("127.0.0.1", port)).unwrap();
    proxy.set_nonblocking(true).unwrap();
    let answered = std::thread::spawn(move || {
        let t0 = Instant::now();
        let mut n = 0;
        while t0.elapsed() < Duration::from_secs(10) {
            match proxy.accept() {
                Ok((mut s, _)) => {
                    use std::io::{Read, Write};
                    s.set_nonblocking(false).unwrap();
                    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
                    let mut buf = [0u8; 4096];
                    let _ = s.read(&mut buf);
                    let _ = s.write_all(
                        b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 4\r\nConnection: close\r\n\r\nbusy",
                    );
                    n += 1;
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        }
        n
    });
    browser.script(apply);
    wait_for(
        &browser,
        "document.getElementById('tune-result').textContent === 'refused: HTTP 503 Service Unavailable: busy'",
        8,
        "a proxy's 503 in words",
    );
    assert!(answered.join().unwrap() > 0);
}
