#!/usr/bin/env bash
# The test command (README and CI run exactly this): provisions what the tests need on a fresh
# machine, starts a throwaway Postgres, then runs the lints, the whole test suite, and a short
# coverage-guided fuzz run of every cargo-fuzz target (scripts/fuzz.sh; needs the nightly toolchain).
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
# After the suite: a sanitizer build of every target (about 20 min cold on a loaded 2-core
# machine, seconds when fuzz/target is warm), then 20 s per target.
scripts/fuzz.sh
