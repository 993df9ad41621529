#!/usr/bin/env bash
# Side-by-side timings of the kernel paths (docs/performance.md, "Kernel paths"), in one run:
#  1. dce on AVX2 next to PyTorch held to AVX2: training (paper preset, batch 16) and encode
#     (batch 1), `dce bench --no-layers --rounds 3`;
#  2. dce on AVX-512 next to PyTorch's default, where the CPU has AVX-512;
#  3. the portable release binary (.cargo/config.toml's x86-64-v2 baseline) on each path the CPU
#     has, next to a binary built with -C target-cpu=native, alternating;
#  4. `dce collide` (exact, 150 synthetic frames) on both binaries and on the portable path.
# Builds both binaries first (slim, no rerun). Needs python3 with torch and numpy for 1 and 2.
# The machine's speed drifts: quote medians and ratios, with the date, commit and load printed.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-$(mktemp -d)}"
PORTABLE_DIR="${PORTABLE_DIR:-target}"
NATIVE_DIR="${NATIVE_DIR:-target/native}"
echo "== building the portable binary ($PORTABLE_DIR) and a native one ($NATIVE_DIR)"
CARGO_TARGET_DIR="$PORTABLE_DIR" cargo build --release --no-default-features
RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR="$NATIVE_DIR" cargo build --release --no-default-features
P="$PORTABLE_DIR/release/dce"
N="$NATIVE_DIR/release/dce"
load() { cut -d' ' -f1-3 /proc/loadavg; }
echo "== $(date -u +%FT%TZ), commit $(git rev-parse --short HEAD), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), $(nproc) cores, load $(load)"
echo "== paths here: $(for i in portable avx2 avx512 neon; do DCE_KERNELS=$i "$P" completions bash >/dev/null 2>&1 && printf '%s ' $i; done)"
has() { DCE_KERNELS=$1 "$P" completions bash >/dev/null 2>&1; }

if has avx2; then
    echo "== 1. DCE_KERNELS=avx2 ATEN_CPU_CAPABILITY=avx2 DNNL_MAX_CPU_ISA=AVX2 dce bench --no-layers --rounds 3"
    DCE_KERNELS=avx2 ATEN_CPU_CAPABILITY=avx2 DNNL_MAX_CPU_ISA=AVX2 "$P" --quiet bench --no-layers --rounds 3
fi
if has avx512; then
    echo "== 2. DCE_KERNELS=avx512 dce bench --no-layers --rounds 3 (PyTorch's default capability)"
    DCE_KERNELS=avx512 "$P" --quiet bench --no-layers --rounds 3
fi
echo "== 3. portable binary per path vs native binary, dce bench --no-layers --no-torch, 2 rounds"
for r in 1 2; do
    for path in portable avx2 avx512 neon; do
        has $path || continue
        echo "-- round $r: portable binary, DCE_KERNELS=$path (load $(load))"
        DCE_KERNELS=$path "$P" --quiet bench --no-layers --no-torch | grep -E "kernels|training|encode"
    done
    echo "-- round $r: native binary, best path (load $(load))"
    "$N" --quiet bench --no-layers --no-torch | grep -E "kernels|training|encode"
done
echo "== 4. dce collide, exact, 150 frames (seconds), 2 rounds"
"$P" --quiet synth "$OUT/s150.mcap" --frames 150
for r in 1 2; do
    for run in "portable-binary:$P:" "portable-binary-portable-path:$P:portable" "native-binary:$N:"; do
        IFS=: read -r name bin path <<<"$run"
        s=$(date +%s.%N)
        DCE_KERNELS=$path "$bin" --quiet collide "$OUT/s150.mcap" "$OUT/out.mcap" --robot-radius 0.2
        echo "-- round $r: $name: $(echo "$(date +%s.%N) - $s" | bc) s"
    done
done
echo "== done, load $(load)"
