//! dashpose: dashcam clips in, accurate relative camera poses out.
//!
//! The module map follows the data flow (see `README.md`, "Code tour"). Dependencies point down
//! only: `commands` → `api`/`worker`/`eval` → `queue`/`pipeline`/`synth` → `store`/`blobs`/
//! `dataset` → `domain` → `geometry`. `geometry` is the leaf and uses nalgebra only; `pipeline`
//! is synchronous compute and knows nothing of tokio, sqlx or axum.

/// HTTP API (axum + utoipa); knows store/queue/blobs, never the pipeline internals.
pub mod api;
/// Clip and frame files on disk: temp file → fsync → rename.
pub mod blobs;
/// Subcommands of the `dashpose` binary: argument structs and their `run` functions.
pub mod commands;
/// Service configuration: one clap struct per service command, validated once.
pub mod config;
/// Back-office pages (jobs, job, pair; SVG plots, match pictures) on the API's router and loaders.
pub mod dashboard;
/// Readers and writers for the on-disk sequence formats (KITTI poses/calib, pair files).
pub mod dataset;
/// Plain data types shared by the pipeline, the store and the API; no IO.
pub mod domain;
/// `dashpose eval`: pair files → pipeline modes → AUC tables.
pub mod eval;
/// Deterministic crash points (`DASHPOSE_CRASH_AT`) for the crash suite; no-ops otherwise.
pub mod failpoint;
/// Fuzz entry points (one per outside-input parser) shared by `cargo fuzz` and the in-suite harness.
pub mod fuzzing;
/// Two-view geometry: minimal solvers, Sampson distance, RANSAC, pose errors, AUC. nalgebra only.
pub mod geometry;
/// Resumable uploads, the byte half: chunk files under `uploads/`, expiry of abandoned sessions.
pub mod ingest;
/// Synchronous compute: frame decoding, feature extraction, matching, pair estimation.
pub mod pipeline;
/// Task lifecycle on the store: enqueue, claim (lease), heartbeat, complete, retry, reap.
pub mod queue;
/// The only place that speaks SQL: the store trait and its SQLite and Postgres adapters.
pub mod store;
/// `dashpose synth`: deterministic synthetic dashcam sequences with exact ground truth.
pub mod synth;
/// Camera telemetry: GPMF/CAMM in MP4, GPX/NMEA side files, alignment to frames, distance
/// sampling, the gyro/GPS motion prior, GeoJSON. Uses `geometry` only.
pub mod telemetry;
/// Signed webhook deliveries of job events, retried with back-off, with a delivery log.
pub mod webhooks;
/// Bridges async and compute: claim loop, heartbeats, compute threads owning the pipeline.
pub mod worker;
