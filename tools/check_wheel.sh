#!/usr/bin/env bash
# Builds the wheel and checks it as a user would get it: a fresh virtual environment outside the checkout,
# `pip install` of the wheel (its dependencies from the package index), `mflc list` (every experiment file is
# package data) and `mflc train d1_subject2_p8m8` through this checkout's native firmware (the wheel carries no
# firmware: MFLC_BUILD_NATIVE points at the build). Needs the network for the dependencies; not part of test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
.venv/bin/pip wheel -q --no-deps -w "$work/dist" .
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q "$work"/dist/mflc-*.whl
cd "$work"
echo "== mflc list"
"$work/venv/bin/mflc" list
n=$("$work/venv/bin/mflc" list | wc -l)
[ "$n" -eq "$(ls "$root"/experiments/*.toml | wc -l)" ] || { echo "check_wheel: $n experiments listed" >&2; exit 1; }
echo "== mflc train d1_subject2_p8m8"
build=$root/build/native-release; [ -x "$build/mflc_fw" ] || build=$root/build/native
MFLC_BUILD_NATIVE=$build "$work/venv/bin/mflc" train d1_subject2_p8m8 --no-progress
test -s "$work/runs/d1_subject2_p8m8/native/results.json"
echo "check_wheel: ok"
