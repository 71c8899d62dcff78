//! Helpers shared by the integration test areas.

/// Environment variable naming the throwaway Postgres cluster (set by `scripts/postgres.sh`).
pub const POSTGRES_URL_VAR: &str = "DASHPOSE_TEST_POSTGRES_URL";

/// A Postgres URL whose `search_path` is a fresh schema (named `{prefix}_{uuid}`), so tests never
/// see each other's rows; `None`, with a printed reason, when no test cluster is configured.
pub async fn postgres_schema_url(prefix: &str) -> Option<String> {
    let Ok(base) = std::env::var(POSTGRES_URL_VAR) else {
        eprintln!(
            "skipping the Postgres half: {POSTGRES_URL_VAR} is not set \
             (run `source scripts/postgres.sh` first)"
        );
        return None;
    };
    let schema = format!("{prefix}_{}", uuid::Uuid::new_v4().simple());
    let admin = sqlx::PgPool::connect(&base)
        .await
        .expect("connect to test Postgres");
    sqlx::query(&format!("CREATE SCHEMA {schema}"))
        .execute(&admin)
        .await
        .expect("schema");
    admin.close().await;
    let sep = if base.contains('?') { '&' } else { '?' };
    Some(format!("{base}{sep}options[search_path]={schema}"))
}

/// One multipart part: name, optional file name, bytes.
pub type Part<'a> = (&'a str, Option<&'a str>, Vec<u8>);

/// A `multipart/form-data` body: `(content type with its boundary, body)`.
pub fn multipart(parts: &[Part<'_>]) -> (String, Vec<u8>) {
    let boundary = "dashpose-test-boundary-7d1e";
    let mut body = Vec::new();
    for (name, file, data) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        match file {
            Some(f) => body.extend_from_slice(
                format!(
                    "Content-Disposition: form-data; name=\"{name}\"; filename=\"{f}\"\r\n\
                     Content-Type: application/octet-stream\r\n\r\n"
                )
                .as_bytes(),
            ),
            None => body.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
            ),
        }
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// A zip archive of `(name, bytes)` entries, in the given order.
pub fn zip_of(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    use std::io::Write;
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for (name, data) in entries {
        zip.start_file(name.as_str(), zip::write::SimpleFileOptions::default())
            .expect("zip entry");
        zip.write_all(data).expect("zip write");
    }
    zip.finish().expect("zip").into_inner()
}

/// A short synthetic drive from `dashpose::synth` (KITTI camera at a third of its resolution, no
/// degradation, no supersampling) as an upload: frames, their zip, the KITTI `poses.txt`.
pub struct SyntheticClip {
    pub frames: Vec<image::GrayImage>,
    pub zip: Vec<u8>,
    pub poses_txt: String,
    pub poses: Vec<dashpose::geometry::RelativePose>,
    pub intrinsics: dashpose::geometry::Intrinsics,
}

impl SyntheticClip {
    pub fn new(frames: usize, seed: u64) -> Self {
        use dashpose::synth::{Preset, Sequence, SynthConfig};
        let mut config = SynthConfig::new(Preset::Kitti, seed).with_size(414, 126);
        config.frames = Some(frames);
        config.supersample = false;
        let intrinsics = config.intrinsics;
        let sequence = Sequence::new(config).expect("synthetic sequence");
        let (w, h) = (sequence.view().width as u32, sequence.view().height as u32);
        let frames: Vec<image::GrayImage> = (0..sequence.len())
            .map(|i| {
                image::GrayImage::from_raw(w, h, sequence.render(i).image).expect("frame size")
            })
            .collect();
        let entries: Vec<(String, Vec<u8>)> = frames
            .iter()
            .enumerate()
            .map(|(i, img)| {
                let mut out = std::io::Cursor::new(Vec::new());
                img.write_to(&mut out, image::ImageFormat::Png)
                    .expect("png");
                (format!("{i:06}.png"), out.into_inner())
            })
            .collect();
        let poses_txt: String = sequence
            .poses()
            .iter()
            .map(|p| {
                p.to_row_major_3x4()
                    .iter()
                    .map(|x| format!("{x:.12e}"))
                    .collect::<Vec<_>>()
                    .join(" ")
                    + "\n"
            })
            .collect();
        Self {
            zip: zip_of(&entries),
            frames,
            poses_txt,
            poses: sequence.poses().to_vec(),
            intrinsics,
        }
    }
}

/// A migrated store at `url`, a blob directory under `dir` and the API state over both (64 MiB
/// upload limit, default decode limits).
pub async fn app_state(
    url: &str,
    dir: &std::path::Path,
) -> (
    dashpose::store::Store,
    dashpose::blobs::Blobs,
    dashpose::api::AppState,
) {
    use dashpose::store::{Store, StoreOptions};
    let store = Store::connect(url, StoreOptions::default())
        .await
        .expect("connect");
    store.migrate().await.expect("migrate");
    let blobs = dashpose::blobs::Blobs::open(dir.join("data")).expect("blobs");
    let state = dashpose::api::AppState::new(
        store.clone(),
        blobs.clone(),
        64 << 20,
        dashpose::pipeline::decode::DecodeLimits::default(),
    );
    (store, blobs, state)
}

/// A fresh API key of `scope` in `store`; returns its secret token.
pub async fn api_token(store: &dashpose::store::Store, scope: &dashpose::domain::Scope) -> String {
    store
        .create_api_key(scope, Some("test"))
        .await
        .expect("create api key")
        .1
}

/// The `Authorization` header value that presents `token`.
pub fn bearer(token: &str) -> String {
    format!("Bearer {token}")
}

/// Reads a `dashpose serve` child's stderr until its "listening on" line and returns the address;
/// the rest of stderr keeps draining on a thread (so the child never blocks on a full pipe).
pub fn listen_addr(child: &mut std::process::Child) -> std::net::SocketAddr {
    use std::io::BufRead;
    let stderr = child.stderr.take().expect("piped stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("serve printed no listen line");
        if let Some(rest) = line.split("listening on http://").nth(1) {
            let addr = rest.split_whitespace().next().expect("addr");
            return addr.parse().expect("socket addr");
        }
    }
}
