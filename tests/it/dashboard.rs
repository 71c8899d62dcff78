//! The back-office dashboard against a real service: SQLite store, blob directory, in-process
//! workers running the real pipeline (SIFT + RANSAC), the API router on a real listener. The
//! clip is a short synthetic drive with ground truth (`support::SyntheticClip`), uploaded over
//! HTTP like a fleet client does.
//!
//! The clip is uploaded with fleet A's key; pages are read with a back-office key (sees every
//! fleet), fleet A's key (its own) and fleet B's (sees nothing of A: 404s, an empty list).
//!
//! Two tests: the pages and the match picture over plain HTTP (always run), and the same pages
//! driven in headless Chromium through chromedriver with `fantoccini`, logging in with the
//! back-office key through the login form. The browser test skips,
//! with a printed reason, only when Chromium or chromedriver is absent and
//! `DASHPOSE_REQUIRE_BROWSER` is unset; `scripts/test.sh` sets it, so CI always runs it (and
//! `scripts/provision.sh` installs both). It writes screenshots of the job and pair pages to
//! `target/dashboard/` (the CI artefacts; `docs/dashboard_job.png` is a copy of the first).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{HeaderMap, Request, StatusCode};
use serde_json::{json, Value};

use dashpose::api;
use dashpose::domain::Scope;
use dashpose::pipeline::PipelineConfig;
use dashpose::worker::{pipeline_factory, WorkerConfig, WorkerPool};

use crate::support::{api_token, app_state, bearer, multipart, SyntheticClip};

/// Frames of the synthetic clip: with gaps 1..=2, 2 * FRAMES - 3 pairs.
const FRAMES: usize = 8;
/// Seed of the synthetic drive.
const SEED: u64 = 11;
/// Longest wait for the job (the real pipeline on 8 small frames takes seconds; this bounds a
/// hang on a loaded machine) and for a page element in the browser.
const JOB_DEADLINE: Duration = Duration::from_secs(180);
const ELEMENT_DEADLINE: Duration = Duration::from_secs(60);
/// Set to make a missing browser a failure instead of a skip (CI sets it).
const REQUIRE_BROWSER_VAR: &str = "DASHPOSE_REQUIRE_BROWSER";
/// Browser window: wide enough for the trajectory and both accuracy plots side by side.
const WINDOW: (u32, u32) = (1400, 1300);

type HttpClient =
    hyper_util::client::legacy::Client<hyper_util::client::legacy::connect::HttpConnector, Body>;

/// A running service: listener, workers, and the directory holding database and blobs.
struct Served {
    addr: SocketAddr,
    /// Tokens of a back-office key and of two fleets' keys.
    back_office: String,
    fleet_a: String,
    fleet_b: String,
    client: HttpClient,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: tokio::task::JoinHandle<std::io::Result<()>>,
    pool: WorkerPool,
    _dir: tempfile::TempDir,
}

impl Served {
    async fn start() -> Served {
        let dir = tempfile::tempdir().expect("temp dir");
        let url = format!("sqlite://{}", dir.path().join("dashpose.db").display());
        let (store, blobs, state) = app_state(&url, dir.path()).await;
        let back_office = api_token(&store, &Scope::BackOffice).await;
        let fleet_a = api_token(&store, &Scope::Fleet("fleet-a".into())).await;
        let fleet_b = api_token(&store, &Scope::Fleet("fleet-b".into())).await;
        let config = WorkerConfig {
            threads: 2,
            poll: Duration::from_millis(50),
            name: "dashboard-test".into(),
            ..WorkerConfig::default()
        };
        let pool = WorkerPool::spawn(
            store,
            blobs,
            config,
            pipeline_factory(PipelineConfig::default()),
        )
        .expect("workers");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(api::serve(listener, state, async {
            let _ = stopped.await;
        }));
        let client =
            hyper_util::client::legacy::Client::builder(hyper_util::rt::TokioExecutor::new())
                .build_http();
        Served {
            addr,
            back_office,
            fleet_a,
            fleet_b,
            client,
            stop: Some(stop),
            server,
            pool,
            _dir: dir,
        }
    }

    async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let _ = tokio::time::timeout(Duration::from_secs(10), self.server).await;
        self.pool.shutdown().await;
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    async fn request(&self, request: Request<Body>) -> (StatusCode, HeaderMap, Vec<u8>) {
        let response = self.client.request(request).await.expect("request");
        let (parts, body) = response.into_parts();
        let bytes = axum::body::to_bytes(Body::new(body), 64 << 20)
            .await
            .expect("body");
        (parts.status, parts.headers, bytes.to_vec())
    }

    /// `GET` with the back-office key.
    async fn get(&self, path: &str) -> (StatusCode, HeaderMap, Vec<u8>) {
        self.get_as(Some(&self.back_office), path).await
    }

    async fn get_as(&self, token: Option<&str>, path: &str) -> (StatusCode, HeaderMap, Vec<u8>) {
        let mut request = Request::get(self.url(path));
        if let Some(token) = token {
            request = request.header("authorization", bearer(token));
        }
        self.request(request.body(Body::empty()).expect("request"))
            .await
    }

    async fn post_form(
        &self,
        path: &str,
        form: &str,
        cookie: Option<&str>,
    ) -> (StatusCode, HeaderMap) {
        let mut request = Request::post(self.url(path))
            .header("content-type", "application/x-www-form-urlencoded");
        if let Some(cookie) = cookie {
            request = request.header("cookie", cookie);
        }
        let (status, headers, _) = self
            .request(request.body(Body::from(form.to_string())).expect("request"))
            .await;
        (status, headers)
    }

    async fn get_json(&self, path: &str) -> Value {
        let (status, _, body) = self.get(path).await;
        assert_eq!(status, StatusCode::OK, "{path}");
        serde_json::from_slice(&body).expect("json")
    }

    /// Uploads the synthetic clip with its ground truth, pairs at gaps 1..=2, with fleet A's key;
    /// returns the job id.
    async fn upload(&self, clip: &SyntheticClip) -> String {
        let k = clip.intrinsics;
        let meta = json!({"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
                          "pairs": {"min_gap": 1, "max_gap": 2}, "vehicle_id": "truck-7"});
        let (content_type, body) = multipart(&[
            ("metadata", None, serde_json::to_vec(&meta).expect("json")),
            ("frames", None, clip.zip.clone()),
            ("ground_truth", None, clip.poses_txt.clone().into_bytes()),
        ]);
        let request = Request::post(self.url("/clips"))
            .header("content-type", content_type)
            .header("authorization", bearer(&self.fleet_a))
            .body(Body::from(body))
            .expect("request");
        let (status, _, body) = self.request(request).await;
        let created: Value = serde_json::from_slice(&body).expect("json");
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        created["job_id"].as_str().expect("job id").to_string()
    }

    async fn wait_final(&self, job: &str) -> Value {
        let start = Instant::now();
        loop {
            let view = self.get_json(&format!("/jobs/{job}")).await;
            if ["succeeded", "failed", "canceled"].contains(&view["status"].as_str().unwrap_or(""))
            {
                return view;
            }
            assert!(start.elapsed() < JOB_DEADLINE, "job not final: {view}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

fn text(body: &[u8]) -> String {
    String::from_utf8_lossy(body).into_owned()
}

/// The pages and the match picture over plain HTTP: what the browser test sees, checked without
/// a browser, plus the error answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_pages_and_match_picture_over_http() {
    let svc = Served::start().await;
    let clip = SyntheticClip::new(FRAMES, SEED);
    let job = svc.upload(&clip).await;
    let view = svc.wait_final(&job).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let poses = svc.get_json(&format!("/jobs/{job}/poses")).await;
    let pairs = poses["pairs"].as_array().expect("pairs").len();
    assert_eq!(pairs, 2 * FRAMES - 3);

    let (status, headers, body) = svc.get("/dashboard").await;
    let list = text(&body);
    assert_eq!(status, StatusCode::OK, "{list}");
    assert!(headers["content-type"]
        .to_str()
        .unwrap_or("")
        .starts_with("text/html"));
    assert!(list.contains(&format!("data-job=\"{job}\"")), "{list}");
    assert!(list.contains("truck-7"), "the vehicle is listed");
    assert!(
        !list.contains("https://"),
        "nothing is loaded from elsewhere"
    );
    let (_, _, body) = svc.get("/dashboard?status=failed&vehicle_id=").await;
    assert!(
        !text(&body).contains(&format!("data-job=\"{job}\"")),
        "filtered out"
    );
    let (_, _, body) = svc.get("/dashboard?vehicle_id=truck-7").await;
    assert!(text(&body).contains(&format!("data-job=\"{job}\"")));
    let (status, _, body) = svc.get("/dashboard?status=paused").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(
        text(&body).contains("status"),
        "the page names the bad filter"
    );

    let (status, _, body) = svc.get(&format!("/dashboard/jobs/{job}")).await;
    let page = text(&body);
    assert_eq!(status, StatusCode::OK, "{page}");
    let trajectory = poses["trajectory"].as_array().expect("trajectory").len();
    assert_eq!(
        page.matches("<circle class=\"frame\"").count(),
        trajectory,
        "one dot per trajectory point"
    );
    assert_eq!(page.matches("<tr class=\"pair\"").count(), pairs);
    for id in ["id=\"recall\"", "id=\"histogram\"", "id=\"timings\""] {
        assert!(page.contains(id), "{id} on the job page");
    }

    let png_path = format!("/jobs/{job}/pairs/0/matches.png");
    let (status, headers, plain) = svc.get(&png_path).await;
    assert_eq!(status, StatusCode::OK, "{}", text(&plain));
    assert_eq!(headers["content-type"], "image/png");
    assert_eq!(headers["x-epipolar-source"], "none");
    let picture = image::load_from_memory(&plain).expect("png").to_rgb8();
    let (w, h) = clip.frames[0].dimensions();
    assert_eq!(picture.dimensions(), (2 * w, h), "frames side by side");
    let green = picture.pixels().filter(|p| p.0 == [40, 220, 60]).count();
    assert!(green > 0, "inlier matches are drawn green");
    let (status, headers, lines) = svc.get(&format!("{png_path}?epipolar=1")).await;
    assert_eq!(status, StatusCode::OK);
    let expected = if poses["pairs"][0]["prior"].is_object() {
        "prior"
    } else {
        "estimate"
    };
    assert_eq!(
        headers["x-epipolar-source"], expected,
        "the prior's lines when the pair has one, else the estimate's"
    );
    assert_ne!(lines, plain, "epipolar lines change the picture");

    let (status, _, body) = svc.get(&format!("/jobs/{job}/pairs/999/matches.png")).await;
    assert_eq!(status, StatusCode::NOT_FOUND, "{}", text(&body));
    let (status, _, _) = svc.get(&format!("{png_path}?epipolar=maybe")).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    let (status, _, body) = svc.get(&format!("/dashboard/jobs/{job}/pairs/0")).await;
    assert_eq!(status, StatusCode::OK);
    // minijinja escapes `/` in values as `&#x2f;`, which the browser reads back as `/`.
    let escaped = png_path.replace('/', "&#x2f;");
    assert!(
        text(&body).contains(&escaped),
        "the pair page shows the picture"
    );
    let (status, _, _) = svc.get("/dashboard/jobs/not-a-uuid").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    // Scoping and login: the same keys and the same 404s as the JSON API.
    let (status, _, body) = svc.get_as(None, "/dashboard").await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert!(
        text(&body).contains("id=\"login-key\""),
        "a login form instead of the page"
    );
    let (status, _, body) = svc
        .get_as(Some(&svc.fleet_a), &format!("/dashboard/jobs/{job}"))
        .await;
    assert_eq!(status, StatusCode::OK, "fleet A sees its own job");
    assert!(
        text(&body).contains("fleet fleet-a"),
        "the page says who is looking"
    );
    let (_, _, body) = svc.get_as(Some(&svc.fleet_b), "/dashboard").await;
    assert!(
        !text(&body).contains(&job),
        "fleet B's list has none of fleet A's jobs"
    );
    for path in [
        format!("/dashboard/jobs/{job}"),
        format!("/dashboard/jobs/{job}/pairs/0"),
        png_path.clone(),
    ] {
        let (status, _, _) = svc.get_as(Some(&svc.fleet_b), &path).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "fleet B: {path}");
    }
    let (status, _, _) = svc.get_as(None, &png_path).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    let next = format!("/dashboard/jobs/{job}");
    let (status, headers) = svc
        .post_form(
            "/dashboard/login",
            &format!("key={}&next={next}", svc.back_office),
            None,
        )
        .await;
    assert_eq!(status, StatusCode::SEE_OTHER);
    assert_eq!(headers["location"], next.as_str());
    let set_cookie = headers["set-cookie"].to_str().expect("cookie");
    assert!(
        set_cookie.contains("HttpOnly") && set_cookie.contains("SameSite=Strict"),
        "{set_cookie}"
    );
    let cookie = set_cookie
        .split(';')
        .next()
        .expect("name=value")
        .to_string();
    let request = Request::get(svc.url(&next))
        .header("cookie", &cookie)
        .body(Body::empty())
        .expect("request");
    let (status, _, _) = svc.request(request).await;
    assert_eq!(status, StatusCode::OK, "the cookie authenticates pages");
    let (status, _) = svc
        .post_form("/dashboard/login", "key=dpk_0000&next=/dashboard", None)
        .await;
    assert_eq!(
        status,
        StatusCode::UNAUTHORIZED,
        "an unknown key is refused"
    );
    let (status, headers) = svc
        .post_form(
            "/dashboard/login",
            &format!("key={}&next=//evil.example/", svc.back_office),
            None,
        )
        .await;
    assert_eq!(status, StatusCode::SEE_OTHER);
    assert_eq!(
        headers["location"], "/dashboard",
        "no redirect off the site"
    );
    let (status, headers) = svc.post_form("/dashboard/logout", "", Some(&cookie)).await;
    assert_eq!(status, StatusCode::SEE_OTHER);
    assert!(headers["set-cookie"]
        .to_str()
        .unwrap_or("")
        .contains("Max-Age=0"));

    let (status, headers, _) = svc.get("/dashboard/assets/app.js").await;
    assert_eq!(status, StatusCode::OK);
    assert!(headers["content-type"]
        .to_str()
        .unwrap_or("")
        .contains("javascript"));
    svc.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Headless Chromium

/// Chromium and chromedriver, from `$DASHPOSE_CHROMIUM` / `$DASHPOSE_CHROMEDRIVER` or the PATH.
fn find_browser() -> Option<(PathBuf, PathBuf)> {
    fn find(var: &str, names: &[&str]) -> Option<PathBuf> {
        if let Ok(p) = std::env::var(var) {
            return Some(PathBuf::from(p)).filter(|p| p.is_file());
        }
        let path = std::env::var_os("PATH")?;
        std::env::split_paths(&path)
            .flat_map(|dir| names.iter().map(move |n| dir.join(n)))
            .find(|p| p.is_file())
    }
    let chromium = find("DASHPOSE_CHROMIUM", &["chromium", "chromium-browser"]);
    let driver = find("DASHPOSE_CHROMEDRIVER", &["chromedriver"]);
    match (chromium, driver) {
        (Some(c), Some(d)) => Some((c, d)),
        (c, d) => {
            let missing: Vec<&str> = [(c.is_none(), "chromium"), (d.is_none(), "chromedriver")]
                .iter()
                .filter_map(|(m, n)| m.then_some(*n))
                .collect();
            let why = format!(
                "{} not found (scripts/provision.sh installs Debian's chromium and chromium-driver)",
                missing.join(" and ")
            );
            assert!(
                std::env::var_os(REQUIRE_BROWSER_VAR).is_none(),
                "{REQUIRE_BROWSER_VAR} is set but {why}"
            );
            eprintln!("skipping the browser test: {why}");
            None
        }
    }
}

/// A chromedriver process, killed when dropped.
struct Driver {
    child: Child,
    port: u16,
}

impl Driver {
    fn start(program: &Path) -> Driver {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("free port")
            .port();
        let child = Command::new(program)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        Driver { child, port }
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn connect(driver: &Driver, chromium: &Path, profile: &Path) -> fantoccini::Client {
    let args = [
        "--headless".to_string(),
        "--no-sandbox".into(),
        "--disable-gpu".into(),
        "--disable-background-networking".into(),
        "--disable-component-update".into(),
        "--disable-sync".into(),
        "--no-first-run".into(),
        format!("--user-data-dir={}", profile.display()),
        format!("--window-size={},{}", WINDOW.0, WINDOW.1),
    ];
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({"binary": chromium.display().to_string(), "args": args}),
    );
    let url = format!("http://127.0.0.1:{}", driver.port);
    let start = Instant::now();
    loop {
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        match fantoccini::ClientBuilder::new(connector)
            .capabilities(caps.clone())
            .connect(&url)
            .await
        {
            Ok(client) => return client,
            // chromedriver takes a moment to listen.
            Err(e) if start.elapsed() < Duration::from_secs(20) => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("cannot start a Chromium session through chromedriver: {e}"),
        }
    }
}

/// Polls `script` (a function body returning a value) until `done` accepts its value.
async fn wait_for(
    browser: &fantoccini::Client,
    what: &str,
    script: &str,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let value = browser.execute(script, vec![]).await.unwrap_or(Value::Null);
        if done(&value) {
            return value;
        }
        assert!(
            start.elapsed() < ELEMENT_DEADLINE,
            "{what}: still {value} after {ELEMENT_DEADLINE:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Where screenshots go: `target/dashboard/` of this build (`$CARGO_TARGET_DIR` when set).
fn artefact_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target"));
    let dir = target.join("dashboard");
    std::fs::create_dir_all(&dir).expect("artefact dir");
    dir
}

/// Upload → jobs list (live until the job succeeds) → job page (one trajectory dot per frame)
/// → pair page (the match picture loads, with and without epipolar lines), in real Chromium.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_follows_a_job_from_the_list_to_its_match_picture() {
    let Some((chromium, chromedriver)) = find_browser() else {
        return;
    };
    let started = Instant::now();
    let svc = Served::start().await;
    let clip = SyntheticClip::new(FRAMES, SEED);
    let driver = Driver::start(&chromedriver);
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = connect(&driver, &chromium, profile.path()).await;
    let outcome = browse(&svc, &browser, &clip).await;
    let _ = browser.close().await;
    drop(driver);
    svc.stop().await;
    eprintln!("browser test took {:.1} s", started.elapsed().as_secs_f64());
    if let Err(e) = outcome {
        panic!("{e}");
    }
}

async fn browse(
    svc: &Served,
    browser: &fantoccini::Client,
    clip: &SyntheticClip,
) -> Result<(), fantoccini::error::CmdError> {
    use fantoccini::Locator;

    let job = svc.upload(clip).await;
    // The list is opened while the job runs: its row must turn `succeeded` by itself (events
    // stream, then one reload), without the test reloading.
    // Without the cookie the list answers with the login form; logging in comes back to it.
    browser.goto(&svc.url("/dashboard")).await?;
    browser
        .find(Locator::Id("login-key"))
        .await?
        .send_keys(&svc.back_office)
        .await?;
    browser
        .find(Locator::Id("login-submit"))
        .await?
        .click()
        .await?;
    let row = format!("tr.job[data-job='{job}']");
    wait_for(
        browser,
        "the job's row turns succeeded",
        &format!(
            "const s = document.querySelector(\"{row} .status\"); return s ? s.textContent : null;"
        ),
        |v| v == "succeeded",
    )
    .await;
    let trajectory = svc.get_json(&format!("/jobs/{job}/poses")).await["trajectory"]
        .as_array()
        .map_or(0, Vec::len);
    assert_eq!(trajectory, FRAMES, "every frame of the drive is chained");

    browser
        .find(Locator::Css(&format!("{row} a.job-link")))
        .await?
        .click()
        .await?;
    let dots = wait_for(
        browser,
        "the trajectory SVG",
        "return document.querySelectorAll('svg#trajectory circle.frame').length;",
        |v| v.as_u64().is_some_and(|n| n > 0),
    )
    .await;
    assert_eq!(dots, json!(FRAMES), "one trajectory point per frame");
    let frames: Vec<u64> = browser
        .execute(
            "return [...document.querySelectorAll('svg#trajectory circle.frame')].map(c => +c.dataset.frame);",
            vec![],
        )
        .await?
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_u64).collect())
        .unwrap_or_default();
    assert_eq!(frames, (0..FRAMES as u64).collect::<Vec<_>>());
    for id in ["recall", "histogram"] {
        browser.find(Locator::Css(&format!("svg#{id}"))).await?;
    }
    let shot = browser.screenshot().await?;
    let path = artefact_dir().join("job.png");
    std::fs::write(&path, &shot).expect("write screenshot");
    eprintln!("screenshot of the job page: {}", path.display());

    browser
        .find(Locator::Css("tr.pair[data-pair='0'] a.pair-link"))
        .await?
        .click()
        .await?;
    let loaded = "const i = document.getElementById('matches'); \
                  return i && i.complete ? i.naturalWidth : 0;";
    let (w, _) = clip.frames[0].dimensions();
    let width = wait_for(browser, "the match picture", loaded, |v| {
        v.as_u64().is_some_and(|n| n > 0)
    })
    .await;
    assert_eq!(width, json!(2 * w), "both frames, side by side");
    browser
        .find(Locator::Id("epipolar-toggle"))
        .await?
        .click()
        .await?;
    wait_for(
        browser,
        "the picture with epipolar lines",
        "const i = document.getElementById('matches'); \
         return i.src.includes('epipolar=1') && i.complete ? i.naturalWidth : 0;",
        |v| v.as_u64().is_some_and(|n| n > 0),
    )
    .await;
    let shot = browser.screenshot().await?;
    std::fs::write(artefact_dir().join("pair.png"), &shot).expect("write screenshot");
    Ok(())
}
