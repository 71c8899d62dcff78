//! Integration tests, one binary, grouped by area (one `mod` per area).

mod cli;
mod learned;
