//! Integration tests, one binary, grouped by area.

mod store;
mod api;
