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
