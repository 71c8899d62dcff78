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
