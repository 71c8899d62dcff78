//! The only place that speaks SQL: a narrow store trait with SQLite and Postgres adapters.
