#!/usr/bin/env bash
# The test command (README and CI run exactly this): provisions what the tests need on a fresh
# machine, starts a throwaway Postgres, then runs the lints and the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/provision.sh
source scripts/postgres.sh
# The dashboard's browser test fails instead of skipping when Chromium is missing.
export DASHPOSE_REQUIRE_BROWSER=1
cargo fmt --check
cargo clippy --all-targets --quiet -- -D warnings
# Benches (criterion's test mode) and examples first, so the suite's own summary closes the run.
cargo test --benches --examples --quiet
cargo test --lib --bins --tests
