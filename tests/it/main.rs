//! Integration tests, one binary, grouped by area (one `mod` per area).

mod api;
mod cli;
mod crash;
mod dashboard;
mod eval;
mod fuzz;
mod ingest;
mod learned;
mod matcher;
mod regressor;
mod scorer;
mod store;
mod support;
mod synth;
mod telemetry;
