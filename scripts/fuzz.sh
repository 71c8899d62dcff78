#!/usr/bin/env bash
# Short coverage-guided fuzz run (cargo fuzz, libFuzzer) of every target in fuzz/fuzz_targets/,
# starting from the committed seeds fuzz/corpus/<target>/. CI runs it from scripts/test.sh after
# the suite; it fails when a target crashes (a panic, a sanitizer report, a 5xx from the ingest, a
# hang past PER_INPUT_TIMEOUT_S) and then leaves the input under fuzz/artifacts/<target>/.
#
#   scripts/fuzz.sh                  every target for DASHPOSE_FUZZ_SECONDS (default 20) each
#   scripts/fuzz.sh poses calib      just these
#
# Runs on the nightly toolchain (cargo fuzz builds with -Zsanitizer), or on stable told to accept
# -Z flags when there is no nightly; never skips. Installs cargo-fuzz when absent. libFuzzer
# writes the inputs it finds interesting to the first corpus directory it is given: that is a temp dir here, so the run never
# adds files to the committed corpus (copy one in by hand when it is worth keeping).
set -euo pipefail
cd "$(dirname "$0")/.."

SECONDS_PER_TARGET=${DASHPOSE_FUZZ_SECONDS:-20}
# One input taking this long counts as a hang (the slowest seed, the multipart upload through the
# router, takes about a millisecond).
PER_INPUT_TIMEOUT_S=10

# cargo fuzz passes -Z flags (the sanitizer) to rustc, which only a nightly toolchain accepts. This
# machine's image has one; where it does not, the stable toolchain is told to accept them
# (RUSTC_BOOTSTRAP=1; its rust-std ships the same sanitizer runtimes) rather than skipping the run.
if cargo +nightly --version >/dev/null 2>&1; then
    toolchain=(+nightly)
else
    echo "scripts/fuzz.sh: no nightly toolchain; using stable with RUSTC_BOOTSTRAP=1" >&2
    toolchain=()
    export RUSTC_BOOTSTRAP=1
fi
if ! cargo "${toolchain[@]}" fuzz --version >/dev/null 2>&1; then
    cargo "${toolchain[@]}" install cargo-fuzz --locked
fi

if [ $# -gt 0 ]; then
    targets=("$@")
else
    targets=()
    for f in fuzz/fuzz_targets/*.rs; do
        targets+=("$(basename "$f" .rs)")
    done
fi

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT

cd fuzz
# One build for all targets (the runs below then find it up to date). Release with debug
# assertions and AddressSanitizer, cargo fuzz's defaults.
cargo "${toolchain[@]}" fuzz build
for target in "${targets[@]}"; do
    mkdir -p "$scratch/corpus/$target" "$scratch/tmp/$target"
    log="$scratch/$target.log"
    # TMPDIR: the targets' scratch dirs (never dropped, libFuzzer exits without destructors).
    if ! TMPDIR="$scratch/tmp/$target" cargo "${toolchain[@]}" fuzz run "$target" \
        "$scratch/corpus/$target" "corpus/$target" -- \
        -max_total_time="$SECONDS_PER_TARGET" -timeout="$PER_INPUT_TIMEOUT_S" \
        -print_final_stats=1 >"$log" 2>&1; then
        tail -n 60 "$log" >&2
        echo "scripts/fuzz.sh: $target crashed; the input is under fuzz/artifacts/$target/" >&2
        exit 1
    fi
    done_line=$(grep -E '^#[0-9]+[[:space:]]+DONE' "$log" | tail -n 1)
    echo "fuzz $target (${SECONDS_PER_TARGET}s): ${done_line:-no DONE line}"
done
