#!/usr/bin/env bash
# Builds and runs every cargo-fuzz target of fleetmap, one after the other.
#
#   fuzz/run.sh [RUNS] [TARGET...]     # RUNS defaults to 10000000 (docs/RELIABILITY.md)
#
# Works on stable Rust: cargo-fuzz passes nightly `-Z` flags to rustc (sanitizer coverage,
# AddressSanitizer), which RUSTC_BOOTSTRAP=1 allows. Installs cargo-fuzz if it is missing.
# Each target starts from its committed seeds in fuzz/corpus/<target>/ and adds what it finds
# to fuzz/target/corpus/<target>/ (ignored by git), so the committed corpus stays small.
# A crash stops the run: the input is in fuzz/artifacts/<target>/; reproduce it with
#   RUSTC_BOOTSTRAP=1 cargo fuzz run <target> fuzz/artifacts/<target>/crash-...
# MAX_SECONDS=N stops each target after N seconds even if RUNS are not done.
# SANITIZER=none skips AddressSanitizer (faster; fleetmap forbids unsafe code, so ASan only
# watches dependencies).
# Memory is bounded per input: -rss_limit_mb and -malloc_limit_mb turn an allocation beyond
# them into a reported crash.
set -euo pipefail

runs="${1:-10000000}"
shift || true
cd "$(dirname "$0")/.."
export RUSTC_BOOTSTRAP=1

if ! cargo fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz --locked
fi

targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets < <(cargo fuzz list)
fi

sanitizer=(--sanitizer "${SANITIZER:-address}")
cargo fuzz build "${sanitizer[@]}"
for target in "${targets[@]}"; do
    scratch="fuzz/target/corpus/$target"
    mkdir -p "$scratch"
    echo "== $target: $runs runs"
    start=$(date +%s)
    status=0
    cargo fuzz run "${sanitizer[@]}" "$target" "$scratch" "fuzz/corpus/$target" -- \
        -runs="$runs" -rss_limit_mb=512 -malloc_limit_mb=256 -max_len=4096 -timeout=10 \
        ${MAX_SECONDS:+-max_total_time="$MAX_SECONDS"} -print_final_stats=1 \
        >"fuzz/target/$target.log" 2>&1 || status=$?
    grep -E '^(#[0-9]+ +DONE|stat::number_of_executed_units|stat::average_exec_per_sec|stat::peak_rss_mb|SUMMARY|==[0-9]+==ERROR)' \
        "fuzz/target/$target.log" || true
    echo "== $target: exit $status, $(( $(date +%s) - start )) s wall"
    [ "$status" -eq 0 ] || exit "$status"
done
