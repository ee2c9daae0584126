#!/usr/bin/env bash
# The whole test suite: builds, checks generated files, C unit tests (ASan+UBSan), the bounded fuzz run,
# the no-float check, the PlatformIO configuration, and the Python suite (protocol, plants, firmware in
# lockstep natively and in QEMU, MAVLink peers, learning). Run tools/setup.sh once before.
#   MFLC_FUZZ_RUNS      libFuzzer executions of the codec / application harness (default 600000 / 150000: about
#                       30 s each here), from the committed corpus with a fixed seed: each run explores nearly the
#                       same inputs (libFuzzer with one seed repeats itself closely, not exactly), not new ones
#   MFLC_FUZZ_SEED      libFuzzer's seed (default 1; 0: a new random seed each run, for exploring)
#   MFLC_FUZZ_SECONDS   a cap on each harness's time (default 240), so a very slow machine still ends
#   PYTEST_ARGS         extra pytest arguments (e.g. "-k protocol")
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || { echo "test: run tools/setup.sh first" >&2; exit 2; }
py=.venv/bin/python
export MFLC_REQUIRE_BUILDS=1

echo "== build"
bash tools/build.sh

echo "== lint and format (ruff check, ruff format --check on host/ and hil_sim/)"
.venv/bin/ruff check
.venv/bin/ruff format --check

echo "== types (mypy on host/ and hil_sim/)"
.venv/bin/mypy

echo "== generated files"
$py tools/protogen.py --check
$py tools/gen_vectors.py --check

echo "== C unit tests (ASan + UBSan)"
ctest --test-dir build/native --output-on-failure

echo "== no floating point in the core and the image"
bash tools/check_nofloat.sh firmware/core/*.c firmware/core/proto/can.c firmware/core/proto/slcan.c

echo "== fuzz (libFuzzer, bounded): the codec, then the application layer"
# a fixed seed and a number of executions, not a time, so CI does not find a new input by chance on a change that
# has nothing to do with it (bench/fuzz.py and MFLC_FUZZ_SEED=0 explore; what they find joins the corpus)
secs=${MFLC_FUZZ_SECONDS:-240}
seed=${MFLC_FUZZ_SEED:-1}
read -r runs_proto runs_app <<<"${MFLC_FUZZ_RUNS:-600000 150000}"
for target in proto:corpus:$runs_proto app:corpus_app:$runs_app; do
  name=${target%%:*}; rest=${target#*:}; corpus=${rest%%:*}; runs=${rest#*:}
  work=$(mktemp -d)
  cp -r "tests/fuzz/$corpus" "$work/corpus"
  if build/fuzz/fuzz_$name -seed="$seed" -runs="$runs" -max_total_time="$secs" -max_len=4000 -print_final_stats=1 -artifact_prefix="$work/" \
       "$work/corpus" >"$work/log" 2>&1; then
    grep -E "stat::number_of_executed_units|Done [0-9]+ runs" "$work/log" | sed "s/^/fuzz $name: /"
    echo "fuzz $name: 0 crashes (seed $seed)"
  else
    tail -40 "$work/log"; echo "fuzz $name: CRASH (artifact in $work)"; exit 1
  fi
  rm -rf "$work"
done

echo "== PlatformIO configuration (offline validation)"
.venv/bin/pio project config -d firmware >/dev/null && echo "platformio.ini: valid"

echo "== Python tests"
# shellcheck disable=SC2086
$py -m pytest -q ${PYTEST_ARGS:-}
